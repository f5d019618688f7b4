"""View transformer: geometry by hand, voxel truncation quirk, sparse-CSR pooling == index_add pooling."""
import math

import torch

from beverse.config import DET_GRID, BEVGrid, ViewTransformerConfig
from beverse.model.view_transformer import (CameraGeometry, TransformerLSS, bev_pool_index_add,
                                            frustum_to_ego, voxel_ranks)


def _front_camera(n=1, post_scale=1.0):
    # camera looking along ego +x: camera z -> ego x, camera x -> ego -y, camera y -> ego -z
    rot = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    k = torch.tensor([[100.0, 0.0, 50.0], [0.0, 100.0, 30.0], [0.0, 0.0, 1.0]])
    pr = torch.eye(3) * post_scale
    pr[2, 2] = 1.0
    return CameraGeometry(rot.expand(1, n, 3, 3), torch.tensor([1.5, 0.0, 1.6]).expand(1, n, 3),
                          k.expand(1, n, 3, 3), pr.expand(1, n, 3, 3), torch.zeros(1, n, 3))


def test_geometry_hand_case():
    """Principal point at depth 10 lands 10 m ahead of the camera; a pixel 100 px right lands 10 m to the right."""
    frustum = torch.tensor([[[[50.0, 30.0, 10.0], [150.0, 30.0, 10.0]]]])  # [D=1, fH=1, fW=2, 3]
    pts = frustum_to_ego(frustum, _front_camera())[0, 0, 0, 0]
    assert torch.allclose(pts[0], torch.tensor([11.5, 0.0, 1.6]), atol=1e-5)
    assert torch.allclose(pts[1], torch.tensor([11.5, -10.0, 1.6]), atol=1e-5)


def test_geometry_undoes_image_augmentation():
    """A 0.5x resize (post_rot) of the network input maps pixel (25, 15) back to original (50, 30)."""
    frustum = torch.tensor([[[[25.0, 15.0, 10.0]]]])
    pts = frustum_to_ego(frustum, _front_camera(post_scale=0.5))[0, 0, 0, 0, 0]
    assert torch.allclose(pts, torch.tensor([11.5, 0.0, 1.6]), atol=1e-5)


def test_voxel_truncation_quirk():
    """[docs/QUIRKS.md #5] truncation toward zero: x in (-52.0, -51.2) still lands in cell 0; z in (-30, 10) is kept."""
    pts = torch.tensor([[-51.9, 0.1, 0.0], [-52.1, 0.1, 0.0], [51.1, 51.1, -29.0], [0.0, 0.0, 10.5], [-51.2, -51.2, 0]])
    r = voxel_ranks(pts, DET_GRID)
    assert r[0] == 64 * 128 + 0
    assert r[1] == -1
    assert r[2] == 127 * 128 + 127
    assert r[3] == -1
    assert r[4] == 0


def test_sparse_plan_equals_index_add():
    torch.manual_seed(0)
    cfg = ViewTransformerConfig(dbound=(1.0, 30.0, 1.0), context_channels=8)
    vt = TransformerLSS(16, (64, 176), cfg)
    n = 3
    ang = torch.tensor([0.0, 2.0, -2.0])
    rots = []
    for a in ang:
        yaw = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])
        rots.append(yaw @ torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))
    k = torch.tensor([[80.0, 0, 88], [0, 80.0, 32], [0, 0, 1]])
    cams = CameraGeometry(torch.stack(rots).unsqueeze(0), torch.zeros(1, n, 3), k.expand(1, n, 3, 3),
                          torch.eye(3).expand(1, n, 3, 3), torch.zeros(1, n, 3))
    depth = torch.rand(1, n, 29, 4, 11).softmax(2)
    ctx = torch.randn(1, n, 8, 4, 11)
    ranks = voxel_ranks(vt.geometry(cams), DET_GRID)
    ref = bev_pool_index_add(depth.double(), ctx.double(), ranks, DET_GRID)
    with torch.no_grad():
        fast = vt.splat(depth, ctx, cams)
    assert fast.shape == (1, 8, 128, 128)
    assert torch.allclose(fast.double(), ref, atol=1e-5)
    assert float(ref.abs().sum()) > 0
    # hand check of one cell: sum of depth*ctx over the points with that rank
    flat = ranks.flatten()
    cell = int(flat[flat >= 0][0])
    sel = (ranks[0] == cell)
    vol = (depth[0].unsqueeze(2) * ctx[0].unsqueeze(1)).permute(0, 1, 3, 4, 2)  # [N, D, fH, fW, C]
    assert torch.allclose(fast[0, :, cell // 128, cell % 128], vol[sel].sum(0), atol=1e-5)
    # the plan is reused for the same calibration
    with torch.no_grad():
        vt.splat(depth, ctx, cams)
    assert vt.plan_stats == {"built": 1, "reused": 1}


def test_index_add_path_is_differentiable():
    grid = BEVGrid((-4.0, 4.0, 1.0), (-4.0, 4.0, 1.0))
    depth = torch.rand(1, 1, 2, 1, 3, requires_grad=True)
    ctx = torch.randn(1, 1, 4, 1, 3, requires_grad=True)
    ranks = torch.tensor([[[[[0, 5, -1]], [[5, 5, 63]]]]])
    out = bev_pool_index_add(depth, ctx, ranks, grid)
    assert out.shape == (1, 4, 8, 8)
    out.sum().backward()
    assert depth.grad is not None and ctx.grad is not None
    # the point with rank -1 gets no gradient through the depth
    assert depth.grad[0, 0, 0, 0, 2] == 0
    # cell 5 holds three points
    exp = depth[0, 0, 0, 0, 1] * ctx[0, 0, :, 0, 1] + depth[0, 0, 1, 0, 0] * ctx[0, 0, :, 0, 0] + depth[0, 0, 1, 0, 1] * ctx[0, 0, :, 0, 1]
    assert torch.allclose(out[0, :, 0, 5], exp)
