"""Grid sampler (BevFeatureSlicer): docs/PAPER_TO_CODE.md §14.4 grids, identity for the det grid, exact bilinear resampling."""
import torch

from beverse.config import DET_GRID, MAP_GRID, MOTION_GRID, BEVGrid
from beverse.model.grid_sampler import GridSampler, task_sampling_grid


def test_official_sampling_grids():
    g = task_sampling_grid(DET_GRID, MAP_GRID)
    assert g.shape == (200, 400, 2)
    assert torch.allclose(g[0, 0], torch.tensor([-0.58907, -0.29380]), atol=1e-5)
    m = task_sampling_grid(DET_GRID, MOTION_GRID)
    assert m.shape == (200, 200, 2)
    assert torch.allclose(m[0, 0], torch.tensor([-0.97933, -0.97933]), atol=1e-5)


def test_identity_for_the_source_grid():
    x = torch.randn(1, 3, 128, 128)
    assert GridSampler(DET_GRID)(x, DET_GRID) is x


def test_resampling_a_linear_field_is_exact():
    """Feature = metric x (resp. y) coordinate: the sampled map equals the target cell centres."""
    src = DET_GRID
    xs = torch.tensor([src.bx[0] + j * src.dx[0] for j in range(128)])
    field = torch.stack([xs.view(1, 128).expand(128, 128), xs.view(128, 1).expand(128, 128)]).unsqueeze(0)
    target = BEVGrid((-30.0, 30.0, 0.3), (-15.0, 15.0, 0.3))
    out = GridSampler(src)(field, target)
    assert out.shape == (1, 2, 100, 200)
    tx = torch.arange(-30.0 + 0.15, 30.0, 0.3)[:200]
    ty = torch.arange(-15.0 + 0.15, 15.0, 0.3)[:100]
    assert torch.allclose(out[0, 0, 10], tx, atol=1e-4)
    assert torch.allclose(out[0, 1, :, 7], ty, atol=1e-4)


def test_outside_the_source_is_zero():
    x = torch.ones(1, 1, 128, 128)
    out = GridSampler(DET_GRID)(x, BEVGrid((-80.0, 80.0, 1.0), (-10.0, 10.0, 1.0)))
    assert out[0, 0, 10, 0] == 0 and out[0, 0, 10, 80] == 1
