"""Geometry: pose vectors, the warp operator quirk, the frustum quirk (docs/PAPER_TO_CODE.md §2, §4.3, §4.4, §14.3, §14.6, §13)."""
import math

import torch

from beverse.config import DET_GRID, MOTION_GRID
from beverse.geometry import invert_rigid, make_frustum, mat_to_pose_vec, pose_vec_to_mat, warp_bev


def test_pose_vector_round_trip():
    g = torch.Generator().manual_seed(0)
    vec = torch.rand(50, 6, generator=g, dtype=torch.float64) * 2 - 1
    vec[:, 4] *= 1.2  # keep ry away from +-pi/2
    back = mat_to_pose_vec(pose_vec_to_mat(vec))
    assert torch.allclose(back, vec, atol=1e-10)


def test_pose_vector_convention_is_rx_ry_rz():
    # pure yaw of 90 deg: x axis -> y axis
    m = pose_vec_to_mat(torch.tensor([1.0, 2.0, 3.0, 0, 0, math.pi / 2], dtype=torch.float64))
    assert torch.allclose(m[:3, :3] @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
                          torch.tensor([0.0, 1.0, 0], dtype=torch.float64), atol=1e-12)
    assert m[:3, 3].tolist() == [1.0, 2.0, 3.0]
    rx, ry = 0.3, -0.2
    m = pose_vec_to_mat(torch.tensor([0, 0, 0, rx, ry, 0.0], dtype=torch.float64))
    cx, sx, cy, sy = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry)
    rxm = torch.tensor([[1, 0, 0], [0, cx, -sx], [0, sx, cx]], dtype=torch.float64)
    rym = torch.tensor([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]], dtype=torch.float64)
    assert torch.allclose(m[:3, :3], rxm @ rym)


def test_invert_rigid():
    m = pose_vec_to_mat(torch.tensor([[1.0, -2.0, 0.5, 0.1, 0.2, 0.3]], dtype=torch.float64))
    assert torch.allclose(invert_rigid(m) @ m, torch.eye(4, dtype=torch.float64), atol=1e-12)


def _ramp(grid, axis):
    h, w = grid.shape
    col = torch.arange(w, dtype=torch.float32).view(1, 1, 1, w).expand(1, 1, h, w)
    row = torch.arange(h, dtype=torch.float32).view(1, 1, h, 1).expand(1, 1, h, w)
    return (col if axis == "x" else row).contiguous()


def test_identity_warp_quirk_det_grid():
    """[docs/QUIRKS.md #1] identity warp samples source col 0.496 + 0.99609 j on the det grid (docs/PAPER_TO_CODE.md §14.3)."""
    out = warp_bev(_ramp(DET_GRID, "x"), torch.eye(4).unsqueeze(0), DET_GRID)
    j = torch.arange(128, dtype=torch.float32)
    assert torch.allclose(out[0, 0, 5], 0.496 + 0.99609 * j, atol=2e-3)
    outr = warp_bev(_ramp(DET_GRID, "y"), torch.eye(4).unsqueeze(0), DET_GRID)
    assert torch.allclose(outr[0, 0, :, 7], 0.496 + 0.99609 * j, atol=2e-3)


def test_identity_warp_quirk_motion_grid():
    out = warp_bev(_ramp(MOTION_GRID, "x"), torch.eye(4).unsqueeze(0), MOTION_GRID)
    j = torch.arange(200, dtype=torch.float32)
    assert torch.allclose(out[0, 0, 3], 0.4975 + 0.99749 * j, atol=2e-3)


def test_warp_translation_moves_content_against_motion():
    """Source -> target transform of +8 m in x (ego moved back): a point at x moves by +8 m = +10 cells."""
    x = torch.zeros(1, 1, 128, 128)
    x[0, 0, 64, 40] = 1.0
    m = torch.eye(4).unsqueeze(0)
    m[0, 0, 3] = 8.0
    out = warp_bev(x, m, DET_GRID, mode="nearest")
    r, c = divmod(int(out.flatten().argmax()), 128)
    assert (r, c) in {(64, 50), (63, 50), (64, 49), (63, 49)}


def test_frustum_quirk_values():
    """[docs/QUIRKS.md #6] linspace pixel coordinates; docs/PAPER_TO_CODE.md §13 check values for Tiny and Small."""
    f = make_frustum((256, 704), 16, (1.0, 60.0, 1.0))
    assert f.shape == (59, 16, 44, 3)
    assert torch.allclose(f[0, 0, 1], torch.tensor([16.3488, 0.0, 1.0]), atol=1e-4)
    assert f[-1, -1, -1].tolist() == [703.0, 255.0, 59.0]
    assert abs(float(f.double().sum()) - 21_141_824) < 1.0
    fs = make_frustum((512, 1408), 16, (1.0, 60.0, 1.0))
    assert fs[-1, -1, -1].tolist() == [1407.0, 511.0, 59.0]
    assert abs(float(fs.double().sum()) - 164_316_416) < 4.0
