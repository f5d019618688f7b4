"""View transformer: geometry by hand, voxel truncation quirk, sparse-CSR pooling == an index_add oracle (values and
gradients)."""
import math

import torch

from beverse.config import DET_GRID, BEVGrid, ViewTransformerConfig
from beverse.model.view_transformer import CameraGeometry, PoolingPlan, TransformerLSS, frustum_to_ego, voxel_ranks


def index_add_oracle(depth, context, ranks, grid):
    """The LSS sum pooling written the direct way (test oracle): materialise the outer product depth x context and
    ``index_add`` every point into its cell. depth ``[F, N, D, fH, fW]``, context ``[F, N, C, fH, fW]``, ranks
    ``[F, N, D, fH, fW]`` (-1 = outside) -> ``[F, C*nz, H, W]``."""
    f, c = depth.shape[0], context.shape[2]
    nx, ny, nz = grid.nx
    vol = (depth.unsqueeze(3) * context.unsqueeze(2)).permute(0, 1, 2, 4, 5, 3).reshape(f, -1, c)
    r = ranks.reshape(f, -1)
    outs = []
    for i in range(f):
        kept = r[i] >= 0
        outs.append(vol.new_zeros(nx * ny * nz, c).index_add(0, r[i][kept], vol[i][kept]))
    return torch.stack(outs).view(f, nz, ny, nx, c).permute(0, 4, 1, 2, 3).reshape(f, c * nz, ny, nx)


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


def _three_camera_case():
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
    return vt, cams, depth, ctx


def test_sparse_plan_equals_index_add():
    vt, cams, depth, ctx = _three_camera_case()
    ranks = voxel_ranks(vt.geometry(cams), DET_GRID)
    ref = index_add_oracle(depth.double(), ctx.double(), ranks, DET_GRID)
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


def test_plan_gradients_equal_the_oracle():
    """Training pools through the same CSR plan as inference; its custom backward (M^T @ g for the context, one dot
    product per non-zero for the depth) gives the oracle's gradients."""
    vt, cams, depth, ctx = _three_camera_case()
    depth, ctx = depth.double().requires_grad_(True), ctx.double().requires_grad_(True)
    g = torch.randn(1, 8, 128, 128, dtype=torch.float64)
    plan = vt._plan(cams.frame(0))
    out = plan(depth[0], ctx[0])[None]
    gd, gc = torch.autograd.grad((out * g).sum(), (depth, ctx))
    d2, c2 = depth.detach().clone().requires_grad_(True), ctx.detach().clone().requires_grad_(True)
    ref = index_add_oracle(d2, c2, voxel_ranks(vt.geometry(cams), DET_GRID), DET_GRID)
    rd, rc = torch.autograd.grad((ref * g).sum(), (d2, c2))
    assert torch.allclose(out, ref, atol=1e-12)
    assert float(gd.abs().sum()) > 0 and float(gc.abs().sum()) > 0
    assert torch.allclose(gd, rd, atol=1e-10) and torch.allclose(gc, rc, atol=1e-10)
    # splat with gradients goes the same way (float32 inside, as in training)
    d3, c3 = depth.detach().float().requires_grad_(True), ctx.detach().float().requires_grad_(True)
    (vt.splat(d3, c3, cams) * g.float()).sum().backward()
    assert torch.allclose(d3.grad.double(), rd, atol=1e-3) and torch.allclose(c3.grad.double(), rc, atol=1e-4)


def test_plan_gradients_by_hand():
    """Two cells, three points: cell 5 holds (d0, px1), (d1, px0), (d1, px1); point (d0, px2) is outside."""
    grid = BEVGrid((-4.0, 4.0, 1.0), (-4.0, 4.0, 1.0))
    depth = torch.rand(1, 2, 1, 3, dtype=torch.float64, requires_grad=True)
    ctx = torch.randn(1, 4, 1, 3, dtype=torch.float64, requires_grad=True)
    ranks = torch.tensor([[[[0, 5, -1]], [[5, 5, 63]]]])
    out = PoolingPlan(ranks, grid)(depth, ctx)
    assert out.shape == (4, 8, 8)
    d, c = depth[0, :, 0], ctx[0, :, 0]
    exp5 = d[0, 1] * c[:, 1] + d[1, 0] * c[:, 0] + d[1, 1] * c[:, 1]
    assert torch.allclose(out[:, 0, 5], exp5)
    assert torch.allclose(out[:, 0, 0], d[0, 0] * c[:, 0]) and torch.allclose(out[:, 7, 7], d[1, 2] * c[:, 2])
    w = torch.zeros(4, 8, 8, dtype=torch.float64)
    w[:, 0, 5] = torch.tensor([1.0, 2.0, 3.0, 4.0])
    out.mul(w).sum().backward()
    wv = w[:, 0, 5]
    assert depth.grad[0, 0, 0, 2] == 0  # outside the grid
    assert torch.allclose(depth.grad[0, 1, 0, 1], (wv * c[:, 1]).sum())
    assert depth.grad[0, 0, 0, 0] == 0  # its cell (0) has no gradient
    # pixel 1 reaches cell 5 through two depth bins: its context gradient is (d0 + d1) * w
    assert torch.allclose(ctx.grad[0, :, 0, 1], (d[0, 1] + d[1, 1]) * wv)
    assert torch.allclose(ctx.grad[0, :, 0, 0], d[1, 0] * wv)
