"""Spatio-temporal encoder: conv2d-form causal conv == Conv3d, quirks of alignment and invalid-frame fill."""
import torch
import torch.nn.functional as F

from beverse.config import BEVGrid, DET_GRID, TemporalConfig
from beverse.geometry import pose_vec_to_mat, warp_bev
from beverse.model.temporal import Temporal3DConvModel, align_past_frames, causal_conv3d, fill_invalid_past


def test_causal_conv_equals_conv3d():
    torch.manual_seed(0)
    x = torch.randn(2, 5, 3, 9, 11)
    for k in [(2, 3, 3), (1, 3, 3), (1, 1, 1)]:
        w = torch.randn(4, 5, *k)
        ref = F.conv3d(F.pad(x, (k[2] // 2, k[2] // 2, k[1] // 2, k[1] // 2, k[0] - 1, 0)), w)
        assert torch.allclose(causal_conv3d(x, w), ref, atol=1e-5)


def test_causal_conv_does_not_look_ahead():
    x = torch.zeros(1, 1, 3, 5, 5)
    x[0, 0, 2] = 1.0  # only the last frame is non-zero
    y = causal_conv3d(x, torch.ones(1, 1, 2, 3, 3))
    assert y[0, 0, :2].abs().sum() == 0 and y[0, 0, 2].abs().sum() > 0


def test_alignment_uses_official_composition_order():
    """[docs/QUIRKS.md #2] frame 0 is warped with F_0 @ F_1 (not F_1 @ F_0)."""
    torch.manual_seed(1)
    x = torch.randn(1, 3, 2, 128, 128)
    ego = torch.zeros(1, 7, 6)
    ego[0, 0] = torch.tensor([2.0, 0.5, 0, 0, 0, 0.2])
    ego[0, 1] = torch.tensor([3.0, -0.4, 0, 0, 0, -0.3])
    out = align_past_frames(x, ego, DET_GRID)
    f0, f1 = pose_vec_to_mat(ego[:, 0]), pose_vec_to_mat(ego[:, 1])
    assert torch.allclose(out[:, 0], warp_bev(x[:, 0], f0 @ f1, DET_GRID), atol=1e-6)
    assert not torch.allclose(out[:, 0], warp_bev(x[:, 0], f1 @ f0, DET_GRID), atol=1e-3)
    assert torch.allclose(out[:, 1], warp_bev(x[:, 1], f1, DET_GRID), atol=1e-6)
    assert torch.equal(out[:, 2], x[:, 2])


def test_invalid_fill_quirk():
    """[docs/QUIRKS.md #4] frames 0..v are overwritten with frame v+1, v = first invalid index."""
    x = torch.arange(3.0).view(1, 3, 1, 1, 1).repeat(3, 1, 1, 2, 2)
    valid = torch.tensor([[True, True, True], [False, True, True], [False, False, True]])
    y = fill_invalid_past(x, valid)
    assert y[0, :, 0, 0, 0].tolist() == [0, 1, 2]
    assert y[1, :, 0, 0, 0].tolist() == [1, 1, 2]
    assert y[2, :, 0, 0, 0].tolist() == [1, 1, 2]  # copies frame 1, itself invalid (as the official code)


def test_temporal_model_shapes_params_and_egopose():
    m = Temporal3DConvModel(64, DET_GRID, TemporalConfig()).eval()
    assert sum(p.numel() for p in m.parameters()) == 98_473
    grid = BEVGrid((-8.0, 8.0, 1.0), (-8.0, 8.0, 1.0))
    m = Temporal3DConvModel(8, grid, TemporalConfig()).eval()
    x = torch.randn(2, 3, 8, 16, 16)
    ego = torch.zeros(2, 7, 6)
    with torch.no_grad():
        y = m(x, ego, torch.ones(2, 7, dtype=torch.bool))
        ego2 = ego.clone()
        ego2[:, 1, 0] = 0.0  # same warp ...
        ego2[:, 0, 5] = 0.0
        ego3 = ego.clone()
        ego3[:, 1, 2] = 5.0  # z translation: no change to the BEV warp, but a different ego-pose channel
        y3 = m(x, ego3, torch.ones(2, 7, dtype=torch.bool))
    assert y.shape == (2, 8, 16, 16)
    assert not torch.allclose(y, y3)
