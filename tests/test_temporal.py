"""Spatio-temporal encoder: conv2d-form causal conv == Conv3d, quirks of alignment and invalid-frame fill, and the
alignment's geometry on real synthetic scenes."""
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from beverse.config import BEVGrid, DET_GRID, TemporalConfig, get_config
from beverse.data.augmentation import BevAug, bev_aug_matrix
from beverse.data.dataset import BEVerseDataset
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


SAMPLE_DATA = Path(__file__).resolve().parents[1] / "sample_data"


def _classes(indices: torch.Tensor) -> torch.Tensor:
    """Map indices ``[H, W]`` -> one-hot ``[3, H, W]`` float of the classes divider, crossing, boundary."""
    return torch.stack([(indices == c).float() for c in (1, 2, 3)])


def _iou(a: torch.Tensor, b: torch.Tensor, where: torch.Tensor | None = None) -> float:
    a, b = a > 0.5, b > 0.5
    if where is not None:
        a, b = a & where, b & where
    return ((a & b).sum() / (a | b).sum().clamp(min=1)).item()


@pytest.mark.skipif(not SAMPLE_DATA.is_dir(), reason="no sample_data")
def test_alignment_puts_a_past_frames_static_map_onto_the_present():
    """End to end on the synthetic scenes: the map raster of keyframe k-2 (its own ego frame, as the dataset draws
    it), aligned with the dataset's ``future_egomotions`` of keyframe k, lands on keyframe k's map raster; not
    aligning, or aligning with the reversed motion, lands measurably worse wherever the map changes under the ego's
    3-10 m of travel (crossings, junctions), so a sign or direction error in the warp cannot hide."""
    cfg = get_config("nano")
    ds = BEVerseDataset(SAMPLE_DATA, "v1.0-mini", cfg, None)
    grid = ds.map_grid
    checked = []
    for k in range(2, len(ds), 6):
        if len(checked) == 6:
            break
        if ds.window(k)[0] < 0:
            continue
        present = ds[k]
        ego = present["future_egomotions"][None]  # [1, 7, 6]
        travelled = ego[0, :2, :2].sum(0).norm().item()
        if travelled < 3.0:
            continue
        x = torch.stack([_classes(ds[j]["semantic_indices"]) for j in (k - 2, k - 1, k)])[None]  # [1, 3, 3, H, W]
        target = x[0, 2]
        # compare only where both warps see inside the past frame's map (the rest is zero fill by construction)
        seen = (align_past_frames(torch.ones_like(x), ego, grid)[0, 0, 0] > 0.99) & \
            (align_past_frames(torch.ones_like(x), -ego, grid)[0, 0, 0] > 0.99)
        aligned = _iou(align_past_frames(x, ego, grid)[0, 0], target, seen)
        unaligned = _iou(x[0, 0], target, seen)
        reversed_ = _iou(align_past_frames(x, -ego, grid)[0, 0], target, seen)
        if unaligned > 0.9:  # lines parallel to the motion only: the raster does not change with the translation
            continue
        checked.append((aligned, unaligned, reversed_))
        assert aligned > unaligned + 0.05 and aligned > reversed_ + 0.05, (k, travelled, aligned, unaligned, reversed_)
    assert len(checked) == 6
    assert np.mean([c[0] for c in checked]) > 0.75


def test_alignment_commutes_with_the_bev_augmentation():
    """Aligning augmented maps with ``A C inv(A)`` equals augmenting the aligned maps: the rotation, scale and flips
    of the training augmentation do not change where a past frame lands."""
    grid = BEVGrid((-16.0, 16.0, 0.5), (-16.0, 16.0, 0.5))
    x = torch.zeros(1, 3, 1, 64, 64)
    for f in range(3):  # a static 8 m square ahead of an ego that drives 3 m forward (+x) per frame
        c = 32 + int(round((3.0 * (2 - f)) / 0.5))
        x[0, f, 0, 24:40, c - 8:c + 8] = 1.0
    ego = torch.zeros(1, 7, 6)
    ego[0, :2, 0] = -3.0  # frame k -> k+1 acting on points: a static point's x drops by 3 m
    aug = BevAug(rotation=0.3, scale=1.04, flip_horizontal=True, flip_vertical=True)
    a = torch.from_numpy(bev_aug_matrix(aug)).float()[None]
    plain = align_past_frames(x, ego, grid)
    augmented_x = torch.stack([warp_bev(x[:, f], a, grid) for f in range(3)], 1)
    aligned_aug = align_past_frames(augmented_x, ego, grid, a)
    expected = warp_bev(plain[:, 0], a, grid)
    assert _iou(plain[0, 0], x[0, 2]) > 0.9  # the square of frame 0 lands on the present's
    assert _iou(aligned_aug[0, 0], expected) > 0.85
    assert _iou(aligned_aug[0, 0], augmented_x[0, 2]) > 0.85  # two bilinear resamplings of a 16 px square
    # without the conjugation the motion acts along the wrong (augmented) axes: frame 0 misses the present
    unconjugated = align_past_frames(augmented_x, ego, grid)
    assert _iou(unconjugated[0, 0], augmented_x[0, 2]) < 0.05


def _moving_blobs(gen: torch.Generator, b: int, c: int, size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Three BEV frames ``[b, 3, c, size, size]`` (oldest first) of one Gaussian blob per sample (one random feature
    vector per call), moving 1-2 cells per frame in a random direction over noise; returns (frames, velocity ``[b, 2]`` in
    cells per frame as (x, y), flat index of the blob's present cell ``[b]``)."""
    emb = torch.randn(c, generator=gen)
    x = 0.1 * torch.randn(b, 3, c, size, size, generator=gen)
    ang = 2 * torch.pi * torch.rand(b, generator=gen)
    speed = 1 + torch.rand(b, generator=gen)
    v = torch.stack([ang.cos(), ang.sin()], 1) * speed[:, None]
    centre = size / 4 + (size / 2) * torch.rand(b, 2, generator=gen)
    yy, xx = torch.meshgrid(torch.arange(size).float(), torch.arange(size).float(), indexing="ij")
    for k in range(3):
        p = centre - (2 - k) * v
        g = torch.exp(-((xx - p[:, 0, None, None]) ** 2 + (yy - p[:, 1, None, None]) ** 2) / 2.0)
        x[:, k] += g[:, None] * emb[None, :, None, None]
    cell = centre.round().long()
    return x, v, cell[:, 1] * size + cell[:, 0]


def _fit_displacement(past: bool, steps: int = 300) -> tuple[float, float]:
    """Train a fresh nano Temporal3DConvModel + a small readout on :func:`_moving_blobs` (velocity L1 at the blob's
    present cell); ``past=False`` replaces the past frames by the present one. Returns (L1 over the last 30 steps,
    L1 of predicting 0 on the same batches). 300 steps: at 150 the ratio passed its 0.5 bound on earlier machines but
    was 0.548 on an AMD EPYC with AVX-512 (the trajectory depends on the CPU's kernels); at 300 it is 0.31 there."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    cfg = get_config("nano")
    c, size, b = cfg.view_transformer.context_channels, 24, 8
    tm = Temporal3DConvModel(c, cfg.view_transformer.grid, cfg.temporal)
    head = torch.nn.Sequential(torch.nn.Conv2d(c, 32, 3, padding=1), torch.nn.ReLU(), torch.nn.Conv2d(32, 2, 1))
    opt = torch.optim.AdamW([*tm.parameters(), *head.parameters()], lr=2e-3)
    ego, valid = torch.zeros(b, 7, 6), torch.ones(b, 7, dtype=torch.bool)
    l1s, zeros = [], []
    for step in range(steps):
        x, v, idx = _moving_blobs(gen, b, c, size)
        if not past:
            x = x[:, -1:].expand_as(x).contiguous()
        pred = head(tm(x, ego, valid, align=False)).flatten(2)[torch.arange(b), :, idx]  # [b, 2]
        loss = (pred - v).abs().sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step >= steps - 30:
            l1s.append(loss.item())
            zeros.append(v.abs().sum(-1).mean().item())
    return float(np.mean(l1s)), float(np.mean(zeros))


def test_temporal_model_learns_a_displacement_only_from_the_past_frames():
    """The present output reads the motion between the three frames: a fresh temporal model + readout learn a moving
    blob's velocity (random direction, so no prior helps) to well under the L1 of predicting 0, and do not when the
    past frames are copies of the present one."""
    l1, zero = _fit_displacement(past=True)
    assert l1 < 0.5 * zero, (l1, zero)
    l1_static, zero_static = _fit_displacement(past=False)
    assert l1_static > 0.8 * zero_static, (l1_static, zero_static)
