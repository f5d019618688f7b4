"""Losses: hand-computed focal / CE / L1 / KL values, CenterPoint targets, masking and backward."""
import math

import pytest
import torch

from beverse.config import BEVGrid, DetHeadConfig, HeadConfig, MapHeadConfig, MotionHeadConfig, get_config
from beverse.losses import (
    Penalty, det_loss, det_targets, gaussian_focal_loss, gaussian_kernel, gaussian_radius, map_loss, motion_frame_masks,
    motion_loss, scale_task_losses, total_loss,
)

DET = DetHeadConfig()  # 128 x 128 @ 0.8 m


def _det_preds(cfg: DetHeadConfig, b: int, fill_logit: float = 0.0, requires_grad: bool = False):
    h, w = cfg.grid.shape
    preds = []
    for group in cfg.tasks:
        d = {k: torch.zeros(b, c, h, w) for k, c in [("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2)]}
        d["heatmap"] = torch.full((b, len(group), h, w), fill_logit)
        if requires_grad:
            for v in d.values():
                v.requires_grad_(True)
        preds.append(d)
    return preds


def test_gaussian_focal_loss_hand_values():
    pred = torch.tensor([0.3, 0.2, 0.6])
    target = torch.tensor([1.0, 0.5, 0.0])
    out = gaussian_focal_loss(pred, target)
    expected = torch.tensor([
        -math.log(0.3) * 0.7 ** 2,  # positive: -log(p) (1-p)^2
        -math.log(0.8) * 0.2 ** 2 * 0.5 ** 4,  # negative: -log(1-p) p^2 (1-y)^4
        -math.log(0.4) * 0.6 ** 2,
    ])
    assert torch.allclose(out, expected, atol=1e-6)


def test_gaussian_radius_hand_formula():
    # 4 m x 2 m box on 0.8 m cells: w = 5, l = 2.5; case 3 gives (-1.5 + sqrt(2.25 + 18)) / 2 = 1.5.
    assert gaussian_radius(2.5, 5.0, 0.1) == pytest.approx(1.5)
    # h = w = 10: r1 = (20 + sqrt(400 - 327.27)) / 2 = 14.26, r2 = (40 + sqrt(160)) / 2 = 26.32,
    # r3 = (-4 + sqrt(16 + 144)) / 2 = -2 + 2 sqrt(10) = 4.3246 (the minimum)
    assert gaussian_radius(10, 10, 0.1) == pytest.approx(-2 + 2 * math.sqrt(10))


def test_gaussian_kernel_values():
    g = gaussian_kernel(2)  # sigma = 5/6 -> exp(-d^2 * 0.72)
    assert g.shape == (5, 5)
    assert g[2, 2] == 1.0
    assert g[2, 3] == pytest.approx(math.exp(-0.72), rel=1e-6)
    assert g[0, 0] == pytest.approx(math.exp(-8 * 0.72), rel=1e-5)


def test_det_targets_center_radius_and_regression():
    # x = 0.4 -> cx = 64.5 (col 64, dx 0.5); y = -0.4 -> cy = 63.5 (row 63, dy 0.5). 4 m x 2 m -> radius 2.
    box = torch.tensor([[0.4, -0.4, -1.0, 4.0, 2.0, 2.0, 0.0, 1.0, -2.0]])
    t = det_targets([box], [torch.tensor([0])], DET)
    heat = t.heatmaps[0][0, 0]
    assert heat[63, 64] == 1.0
    assert heat[63, 65] == pytest.approx(math.exp(-0.72), rel=1e-6)
    assert heat[63, 66] == pytest.approx(math.exp(-4 * 0.72), rel=1e-5)
    assert heat[63, 67] == 0.0 and heat[60, 64] == 0.0
    assert int(t.inds[0][0, 0]) == 63 * 128 + 64
    assert t.masks[0][0].sum() == 1
    expected = torch.tensor([0.5, 0.5, 0.0, math.log(4), math.log(2), math.log(2), 0.0, 1.0, 1.0, -2.0])
    assert torch.allclose(t.anno_boxes[0][0, 0], expected, atol=1e-5)
    # other groups are empty
    assert all(h.sum() == 0 for h in t.heatmaps[1:]) and all(m.sum() == 0 for m in t.masks[1:])


def test_det_targets_groups_truncation_and_non_square_grid():
    cfg = DetHeadConfig(grid=BEVGrid((-10.0, 10.0, 1.0), (-5.0, 5.0, 1.0)))  # H = 10, W = 20
    boxes = torch.tensor([
        [3.2, -2.7, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0],  # trailer: cx 13.2, cy 2.3 -> idx 2*20+13
        [-10.3, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0],  # bus: cx -0.3 truncates to col 0 [docs/QUIRKS.md #12]
        [-11.5, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0],  # bus: cx -1.5 -> col -1, skipped
        [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0],  # bus with zero size: skipped
    ])
    labels = torch.tensor([4, 3, 3, 3])  # trailer, bus, bus, bus -> group 2 (bus, trailer)
    t = det_targets([boxes], [labels], cfg)
    assert t.heatmaps[2].shape == (1, 2, 10, 20)
    # class-major order inside the group: the three buses first (slots 0..2), then the trailer (slot 3)
    assert t.masks[2][0, :4].tolist() == [1, 0, 0, 1]
    assert int(t.inds[2][0, 0]) == 5 * 20 + 0
    assert t.anno_boxes[2][0, 0, 0] == pytest.approx(-0.3, abs=1e-5)
    assert int(t.inds[2][0, 3]) == 2 * 20 + 13
    assert t.heatmaps[2][0, 1, 2, 13] == 1.0 and t.heatmaps[2][0, 0, 5, 0] == 1.0
    assert t.anno_boxes[2][0, 3, :2].tolist() == pytest.approx([0.2, 0.3], abs=1e-5)


def test_det_loss_hand_values_and_backward():
    box = torch.tensor([[0.4, -0.4, -1.0, 1.0, 1.0, 2.0, 0.0, 1.0, -2.0]])  # z gravity = 0
    t = det_targets([box, box], [torch.tensor([0]), torch.tensor([0])], DET)
    preds = _det_preds(DET, 2, fill_logit=-30.0, requires_grad=True)  # p clamps to 1e-4
    losses = det_loss(preds, t, DET)
    values = {k: float(v.detach()) for k, v in losses.items()}
    assert set(losses) == {f"task{g}.{k}" for g in range(6) for k in ("loss_heatmap", "loss_bbox")}
    # two positives (one per sample), each -log(1e-4) (1 - 1e-4)^2; negatives ~1e-8 * log-terms
    assert values["task0.loss_heatmap"] == pytest.approx(-math.log(1e-4) * (1 - 1e-4) ** 2, rel=1e-4)
    # |target| sums to 0.5 + 0.5 + 0 + 0 + 0 + log 2 + 0 + 1 + 1 + 2 per object, two objects, / (2 + 1e-4), x 0.25
    per_obj = 5.0 + math.log(2)
    assert values["task0.loss_bbox"] == pytest.approx(0.25 * 2 * per_obj / (2 + 1e-4), rel=1e-5)
    assert values["task1.loss_bbox"] == 0.0
    assert values["task1.loss_heatmap"] < 1e-6
    # single-frame code weights: velocity weighted 0.2
    cfg_1f = get_config("nano-1f").head.det
    l1f = det_loss(preds, t, cfg_1f)["task0.loss_bbox"]
    assert float(l1f.detach()) == pytest.approx(0.25 * 2 * (2.0 + math.log(2) + 0.2 * 3.0) / (2 + 1e-4), rel=1e-5)
    total = sum(losses.values())
    total.backward()
    g = preds[0]["vel"].grad
    assert g is not None and torch.isfinite(g).all()
    assert g[0, 0, 63, 64] == pytest.approx(-0.25 / (2 + 1e-4), rel=1e-4)  # d|0 - 1| / dp = -1
    assert preds[0]["heatmap"].grad is not None


def test_velocity_l2_squares_only_the_velocity_residual():
    """The training aid's box loss: the same hand case, residuals of vx = 1, vy = -2 squared (1 + 4 instead of 1 + 2),
    every other channel still |r|; the gradient at vx is 2 (p - 1) instead of -1."""
    box = torch.tensor([[0.4, -0.4, -1.0, 1.0, 1.0, 2.0, 0.0, 1.0, -2.0]])
    t = det_targets([box, box], [torch.tensor([0]), torch.tensor([0])], DET)
    preds = _det_preds(DET, 2, fill_logit=-30.0, requires_grad=True)
    losses = det_loss(preds, t, DET, velocity_penalty=Penalty.L2)
    per_obj = 0.5 + 0.5 + math.log(2) + 1.0 + 1.0 + 4.0
    assert float(losses["task0.loss_bbox"].detach()) == pytest.approx(0.25 * 2 * per_obj / (2 + 1e-4), rel=1e-5)
    official = det_loss(preds, t, DET)
    assert float(losses["task0.loss_heatmap"].detach()) == float(official["task0.loss_heatmap"].detach())
    cfg_1f = get_config("nano-1f").head.det  # velocity code weight 0.2 applies to the squared residual
    l1f = det_loss(preds, t, cfg_1f, velocity_penalty=Penalty.L2)["task0.loss_bbox"]
    assert float(l1f.detach()) == pytest.approx(0.25 * 2 * (2.0 + math.log(2) + 0.2 * 5.0) / (2 + 1e-4), rel=1e-5)
    losses["task0.loss_bbox"].backward()
    g = preds[0]["vel"].grad
    assert g[0, 0, 63, 64] == pytest.approx(-2 * 0.25 / (2 + 1e-4), rel=1e-4)
    assert g[0, 1, 63, 64] == pytest.approx(4 * 0.25 / (2 + 1e-4), rel=1e-4)  # 2 r with r = 0 - (-2)
    assert preds[0]["reg"].grad[0, 0, 63, 64] == pytest.approx(-0.25 / (2 + 1e-4), rel=1e-4)  # still d|r|


def test_flow_l2_squares_only_the_flow_residual():
    """Motion hand case: the one flow pixel (2, 0) costs 4 under L2 (2 under L1); the offset loss keeps its L1."""
    cfg = MotionHeadConfig(n_future=1)
    preds, labels = _motion_case()
    valid = torch.ones(1, 4, dtype=torch.bool)
    out = motion_loss(preds, labels, None, valid, cfg, flow_penalty=Penalty.L2)
    assert float(out["loss_motion_flow"].detach()) == pytest.approx(4.0, rel=1e-6)
    assert float(out["loss_motion_offset"].detach()) == pytest.approx((3 + 3 + 0.95) / 3, rel=1e-6)
    out["loss_motion_flow"].backward()
    g = preds["instance_flow"].grad
    assert g[0, 0, 0, 1, 1] == pytest.approx(-4.0) and float(g.abs().sum()) == pytest.approx(4.0)


def test_map_loss_weighted_mean_over_pixels():
    logits = torch.zeros(1, 4, 1, 2, requires_grad=True)
    target = torch.tensor([[[0, 2]]])
    loss = map_loss(logits, target, MapHeadConfig())["loss_semantic_seg"]
    assert float(loss.detach()) == pytest.approx((math.log(4) + 2 * math.log(4)) / 2)  # divided by pixels, not weights
    loss.backward()
    assert logits.grad.abs().sum() > 0


def _motion_case(batch: int = 1):
    t, h, w = 2, 4, 4
    seg = torch.zeros(batch, t, h, w, dtype=torch.long)
    seg[:, 0, 0, :2] = 1
    seg[:, 1] = 255
    seg[:, 1, 3, 3] = 0
    centre = torch.zeros(batch, t, 1, h, w)
    centre[:, 0, 0, 0, 0] = 1.0
    offset = torch.full((batch, t, 2, h, w), 255.0)
    offset[:, 0, 0, 0, :2] = 1.0
    offset[:, 0, 1, 0, :2] = -2.0
    offset[:, 1, :, 3, 3] = 0.5
    flow = torch.full((batch, t, 2, h, w), 255.0)
    flow[:, 0, :, 1, 1] = torch.tensor([2.0, 0.0])[None, :]
    labels = {"segmentation": seg, "centerness": centre, "offset": offset, "flow": flow}
    preds = {
        "segmentation": torch.zeros(batch, t, 2, h, w, requires_grad=True),
        "instance_center": torch.zeros(batch, t, 1, h, w, requires_grad=True),
        "instance_offset": torch.zeros(batch, t, 2, h, w, requires_grad=True),
        "instance_flow": torch.zeros(batch, t, 2, h, w, requires_grad=True),
        "present_mu": torch.zeros(batch, 2, 2, 2, requires_grad=True),
        "present_log_sigma": torch.zeros(batch, 2, 2, 2, requires_grad=True),
        "future_mu": torch.ones(batch, 2, 2, 2, requires_grad=True),
        "future_log_sigma": torch.full((batch, 2, 2, 2), math.log(2.0), requires_grad=True),
    }
    return preds, labels


def test_motion_loss_hand_values_and_backward():
    cfg = MotionHeadConfig(n_future=1)
    preds, labels = _motion_case()
    valid = torch.ones(1, 4, dtype=torch.bool)  # receptive field 3 + 1 future
    out = motion_loss(preds, labels, None, valid, cfg)
    l2 = math.log(2)
    # seg: top-4 of 16 per frame; frame 0 [2l2, 2l2, l2, l2], frame 1 [0.95 l2, 0, 0, 0] (255 -> 0); mean of 8
    assert float(out["loss_motion_seg"].detach()) == pytest.approx(5.0 * (6 * l2 + 0.95 * l2) / 8, rel=1e-5)
    # centerness at p = 0.5: every pixel 0.25 l2 (pos and neg alike); frame 1 discounted; one positive
    assert float(out["loss_motion_centerness"].detach()) == pytest.approx((16 * 0.25 * l2) * 1.95, rel=1e-5)
    # offset: 2 pixels of |1| + |-2| in frame 0, one pixel of 2 * 0.5 * 0.95 in frame 1
    assert float(out["loss_motion_offset"].detach()) == pytest.approx((3 + 3 + 0.95) / 3, rel=1e-6)
    assert float(out["loss_motion_flow"].detach()) == pytest.approx(2.0, rel=1e-6)
    # KL per channel: 0 - log 2 - 0.5 + (4 + 1) / 2 = 2 - log 2; two channels; x prob weight 10
    assert float(out["loss_motion_prob"].detach()) == pytest.approx(10 * 2 * (2 - l2), rel=1e-5)
    sum(out.values()).backward()
    for k in ("segmentation", "instance_center", "instance_offset", "instance_flow", "present_mu", "future_mu",
              "future_log_sigma", "present_log_sigma"):
        assert preds[k].grad is not None and torch.isfinite(preds[k].grad).all()
        assert preds[k].grad.abs().sum() > 0, k


def test_motion_loss_past_valid_and_future_masks():
    cfg = MotionHeadConfig(n_future=1)
    preds, labels = _motion_case(batch=2)
    with torch.no_grad():  # sample 1 gets different predictions: must not change anything when masked
        for k in ("segmentation", "instance_center", "instance_offset", "instance_flow", "future_mu"):
            preds[k][1] += 3.0
    valid = torch.tensor([[True, True, True, True], [False, True, True, True]])
    frame_mask, sample_mask = motion_frame_masks(valid, 2)
    assert frame_mask.tolist() == [[True, True], [False, False]] and sample_mask.tolist() == [True, False]
    masked = motion_loss(preds, labels, None, valid, cfg)
    single_preds, single_labels = _motion_case(batch=1)
    single = motion_loss(single_preds, single_labels, None, valid[:1], cfg)
    for k in single:
        assert float(masked[k].detach()) == pytest.approx(float(single[k].detach()), rel=1e-6), k
    # an invalid future frame drops frame 1: offset only from frame 0
    valid_f = torch.tensor([[True, True, True, False]])
    out = motion_loss(single_preds, single_labels, None, valid_f, cfg)
    assert float(out["loss_motion_offset"].detach()) == pytest.approx(3.0)
    # nothing valid: zeros that still backpropagate
    none = motion_loss(single_preds, single_labels, None, torch.tensor([[False, True, True, True]]), cfg)
    assert all(float(v.detach()) == 0.0 for v in none.values())
    sum(none.values()).backward()


def test_single_frame_motion_loss_has_no_flow_or_kl():
    preds, labels = _motion_case()
    preds = {k: v[:, :1] for k, v in preds.items() if k in ("segmentation", "instance_center", "instance_offset")}
    labels = {k: v[:, :1] for k, v in labels.items() if k != "flow"}
    out = motion_loss(preds, labels, None, torch.ones(1, 3, dtype=torch.bool), MotionHeadConfig(n_future=0))
    assert set(out) == {"loss_motion_seg", "loss_motion_centerness", "loss_motion_offset"}
    assert float(out["loss_motion_offset"].detach()) == pytest.approx(3.0)


def test_total_loss_task_weights_and_loss_keys():
    head = HeadConfig()  # 3dod 1, map 10, motion 1
    task_losses = {
        "3dod": {"task0.loss_heatmap": torch.tensor(1.0), "task0.loss_bbox": torch.tensor(0.5)},
        "map": {"loss_semantic_seg": torch.tensor(2.0), "accuracy": torch.tensor(100.0)},
        "motion": {"loss_motion_seg": torch.tensor(3.0)},
    }
    assert float(total_loss(task_losses, head)) == pytest.approx(1.5 + 20.0 + 3.0)
    scaled = scale_task_losses(task_losses, head)
    assert float(scaled["map.loss_semantic_seg"]) == 20.0 and float(scaled["map_sum"]) == 20.0
    with pytest.raises(KeyError):
        total_loss({"motion": {"loss_x": torch.tensor(1.0)}}, get_config("tiny-map").head)
