"""The optional training aids of the demo recipe: depth targets at the frustum rays' pixels (read through the
image augmentation from the dataroot's depth PNGs), the auxiliary depth loss, and past frames encoded without
autograd."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from beverse.config import get_config
from beverse.data.dataset import BEVerseDataset
from beverse.data.depth import cell_depth_targets, depth_bin_targets, feature_cell_pixels, read_depth_png
from beverse.losses import depth_loss
from beverse.model.beverse import BEVerse
from beverse.testing import random_batch

SAMPLE_DATA = Path(__file__).resolve().parents[1] / "sample_data"


def test_cell_pixels_follow_the_frustum_linspace():
    rows, cols = feature_cell_pixels((128, 352), 16)
    # docs/QUIRKS.md #6: u_j = j (W - 1) / (fW - 1), v_i = i (H - 1) / (fH - 1), rounded to the nearest pixel
    assert rows.tolist() == [round(i * 127 / 7) for i in range(8)]
    assert cols.tolist() == [round(j * 351 / 21) for j in range(22)]
    net = np.arange(128 * 352, dtype=np.float32).reshape(128, 352)
    cells = cell_depth_targets(net, 16)
    assert cells.shape == (8, 22)
    assert cells[3, 5] == net[round(3 * 127 / 7), round(5 * 351 / 21)]
    assert cells[-1, -1] == net[127, 351]


def test_depth_bins_nearest_frustum_depth_and_validity():
    d = torch.tensor([0.0, 0.4, 0.6, 1.0, 1.49, 1.51, 59.4, 59.6])
    k, valid = depth_bin_targets(d, (1.0, 60.0, 1.0))
    assert valid.tolist() == [False, False, True, True, True, True, True, False]
    assert k[valid].tolist() == [0, 0, 0, 1, 58]


def test_depth_loss_hand_values():
    b, n, dd, h, w = 1, 2, 59, 2, 3
    gt = torch.zeros(b, n, h, w)
    gt[0, 0, 0, 0] = 5.2   # bin 4
    gt[0, 1, 1, 2] = 30.0  # bin 29
    uniform = torch.full((b, n, dd, h, w), 1.0 / dd)
    assert float(depth_loss(uniform, gt, (1.0, 60.0, 1.0))) == pytest.approx(math.log(dd), rel=1e-6)
    peaked = uniform.clone()
    peaked[0, 0, :, 0, 0] = 0.0
    peaked[0, 0, 4, 0, 0] = 1.0    # right bin: -log 1 = 0
    peaked[0, 1, :, 1, 2] = 0.0
    peaked[0, 1, 28, 1, 2] = 0.5   # wrong neighbour half, right bin 0.25 -> -log 0.25
    peaked[0, 1, 29, 1, 2] = 0.25
    peaked[0, 1, 30, 1, 2] = 0.25
    assert float(depth_loss(peaked, gt, (1.0, 60.0, 1.0))) == pytest.approx(math.log(4) / 2, rel=1e-6)
    assert float(depth_loss(uniform, torch.zeros_like(gt), (1.0, 60.0, 1.0))) == 0.0  # no target cell: 0
    with pytest.raises(ValueError, match="do not match"):
        depth_loss(uniform, gt[:, :1], (1.0, 60.0, 1.0))


def test_dataset_depth_targets_round_trip_through_the_augmentation():
    """Un-project each target cell's pixel through the augmentation (post_rot / post_trans) back to the stored
    image: the stored depth PNG there holds the target (train mode: random resize, crop, flip, rotation)."""
    cfg = get_config("nano")
    ds = BEVerseDataset(SAMPLE_DATA, "v1.0-mini", cfg, None, train=True, seed=3, depth_targets=True)
    item = ds[7]
    gt = item["gt_depth"]
    assert gt.shape == (6, 8, 22) and gt.dtype == torch.float32
    assert float((gt > 0).float().mean()) > 0.5
    rows, cols = feature_cell_pixels(cfg.image_encoder.image_size, cfg.view_transformer.downsample)
    checked = 0
    for ci, cam in enumerate(ds.camera_names):
        raw = read_depth_png(item["meta"]["depth_paths"][-1][cam])
        p = item["post_rots"][-1, ci, :2, :2].double().numpy()
        b = item["post_trans"][-1, ci, :2].double().numpy()
        for i in range(0, 8, 3):
            for j in range(0, 22, 5):
                net = np.array([cols[j], rows[i]], dtype=np.float64)
                u, v = np.linalg.solve(p, net - b)
                iu, iv = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
                if not (0 <= iu < raw.shape[1] and 0 <= iv < raw.shape[0]):
                    assert float(gt[ci, i, j]) == 0.0
                    continue
                # nearest-neighbour remap may land on the neighbour pixel at exact halves
                near = raw[max(iv - 1, 0):iv + 2, max(iu - 1, 0):iu + 2]
                assert np.isclose(near, float(gt[ci, i, j]), atol=1e-3).any()
                checked += 1
    assert checked > 50


def test_past_frames_without_grad_keep_the_forward_and_train_only_the_present_images():
    cfg = get_config("nano")
    torch.manual_seed(0)
    model = BEVerse(cfg)
    model.train()
    for m in model.modules():  # fixed BN statistics, so one call and split calls compute the same function
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()
    batch = random_batch(cfg, 1, seed=1)
    grads, outs = {}, {}
    for past_grad in (True, False):
        model.past_frames_grad = past_grad
        imgs = batch["imgs"].clone().requires_grad_(True)
        out = model({**batch, "imgs": imgs}).outputs
        loss = sum(v.float().square().mean() for d in out["3dod"] for v in d.values()) + out["map"].square().mean()
        loss.backward()
        grads[past_grad], outs[past_grad] = imgs.grad, float(loss.detach())
    assert outs[True] == pytest.approx(outs[False], rel=1e-5)
    assert float(grads[False][:, :-1].abs().max()) == 0.0
    assert float(grads[True][:, :-1].abs().max()) > 0.0
    torch.testing.assert_close(grads[False][:, -1], grads[True][:, -1], rtol=1e-3, atol=1e-7)
