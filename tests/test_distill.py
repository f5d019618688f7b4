"""Output distillation (``beverse train --distill-from``): the losses against hand-computed cases, what is and is
not distilled, and the teacher in a real training step."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from train_fakes import FakeBEVDataset, fake_collate  # noqa: E402
from test_train import _args, _checkpoint, _trained_toy_weights  # noqa: E402

from beverse.distill import distillation_losses, make_teacher, teacher_outputs  # noqa: E402
from beverse.train import Trainer, forward_losses  # noqa: E402


def _det_group(heat: list[float], value: float = 0.0) -> dict[str, torch.Tensor]:
    """One detection group on a 1 x 2 grid, one class: heatmap logits ``heat``, every box channel ``value``."""
    shapes = {"reg": 2, "height": 1, "dim": 3, "rot": 2, "vel": 2}
    group = {k: torch.full((1, c, 1, 2), value) for k, c in shapes.items()}
    group["heatmap"] = torch.tensor(heat).view(1, 1, 1, 2)
    return group


def _logit(p: float) -> float:
    return math.log(p / (1 - p))


def _bkl(p: float, q: float) -> float:
    return p * math.log(p / q) + (1 - p) * math.log((1 - p) / (1 - q))


def test_losses_are_zero_when_the_student_agrees_with_the_teacher():
    t = {"3dod": [_det_group([0.3, -2.0], 0.5)], "map": torch.randn(2, 4, 3, 5)}
    s = {"3dod": [_det_group([0.3, -2.0], 0.5)], "map": t["map"].clone()}
    losses = distillation_losses(s, t)
    assert set(losses) == {"3dod.task0.loss_heatmap", "3dod.task0.loss_box", "map.loss_semantic_seg"}
    for k, v in losses.items():
        assert float(v) == pytest.approx(0.0, abs=1e-6), k


def test_heatmap_and_box_losses_match_a_hand_computed_case():
    """Teacher probabilities 0.8 and 0.2, student 0.6 and 0.2: heatmap loss = KL(0.8 || 0.6) / max(1, 0.8 + 0.2);
    the student's box channels off by 0.1 everywhere: per cell L1 = 0.1 x 8 channels, weights 0.8 / 0.2, so the
    weighted mean is 0.8 and the loss 0.25 x 0.8; the velocity (off by 5) is not distilled."""
    t = {"3dod": [_det_group([_logit(0.8), _logit(0.2)], 0.0)]}
    s = {"3dod": [_det_group([_logit(0.6), _logit(0.2)], 0.1)]}
    s["3dod"][0]["vel"] = torch.full((1, 2, 1, 2), 5.0)
    losses = distillation_losses(s, t)
    assert float(losses["3dod.task0.loss_heatmap"]) == pytest.approx(_bkl(0.8, 0.6) / 1.0, rel=1e-5)
    assert float(losses["3dod.task0.loss_box"]) == pytest.approx(0.25 * 0.8, rel=1e-5)
    # more heat mass than 1: the sum is divided by it (three cells of a teacher at 0.9)
    t2 = {"3dod": [_det_group([_logit(0.9), _logit(0.9)], 0.0)]}
    s2 = {"3dod": [_det_group([_logit(0.5), _logit(0.9)], 0.0)]}
    assert float(distillation_losses(s2, t2)["3dod.task0.loss_heatmap"]) == pytest.approx(
        _bkl(0.9, 0.5) / 1.8, rel=1e-5)


def test_map_loss_is_the_per_cell_softmax_kl_averaged_over_cells():
    teacher = torch.zeros(1, 2, 1, 2)
    teacher[0, :, 0, 0] = torch.tensor([math.log(0.75), math.log(0.25)])  # cell 0: (0.75, 0.25); cell 1: (0.5, 0.5)
    student = torch.zeros(1, 2, 1, 2)  # (0.5, 0.5) in both cells
    kl0 = 0.75 * math.log(0.75 / 0.5) + 0.25 * math.log(0.25 / 0.5)
    loss = distillation_losses({"map": student}, {"map": teacher})["map.loss_semantic_seg"]
    assert float(loss) == pytest.approx(kl0 / 2, rel=1e-5)


def test_distillation_trains_alongside_the_task_losses_and_leaves_velocity_free(tmp_path):
    """A trainer with ``--distill-from`` the weights it starts from: the teacher decodes the student's BEV frames
    into exactly the student's outputs while the weights are equal, so the first real step (batch norms frozen)
    logs every ``distill.*`` entry at 0 and adds them to the total; after that step they are positive, no batch
    norm statistic moved and the teacher still holds the starting weights. Moving the student's heatmap and
    velocity biases: the distillation gradient reaches the heatmap sub-head, not the velocity sub-head."""
    cfg, ds, weights = _trained_toy_weights(tmp_path)
    args = _args(tmp_path / "b", "--max-iters", "3", "--init-from", str(weights), "--distill-from", str(weights),
                 "--distill-weight", "2.5", "--train-only", "temporal_model", "--train-only", "pts_bbox_head")
    trainer = Trainer(cfg, args, dataset=ds, collate_fn=fake_collate)
    assert trainer.teacher is not None and not any(p.requires_grad for p in trainer.teacher.parameters())
    batch = fake_collate([ds[0]])
    device = trainer.info.device

    trainer.module.eval()
    with torch.no_grad():
        staged = trainer.module(batch)
        taught = teacher_outputs(trainer.teacher, staged, batch)
        for g, (s, t) in enumerate(zip(staged.outputs["3dod"], taught["3dod"])):
            for k in t:
                torch.testing.assert_close(s[k], t[k], msg=f"group {g} {k}")
        torch.testing.assert_close(staged.outputs["map"], taught["map"])

    first = trainer.train_step(batch)
    distilled = {k for k in first if k.startswith("distill.")}
    assert len(distilled) == 2 * len(cfg.head.det.tasks) + 1
    assert all(first[k] == pytest.approx(0.0, abs=1e-5) for k in distilled), first
    total = sum(v for k, v in first.items() if "loss" in k and k != "loss")
    assert first["loss"] == pytest.approx(total, rel=1e-5)
    second = trainer.train_step(fake_collate([ds[1]]))
    assert second["distill_sum"] == pytest.approx(sum(second[k] for k in distilled), rel=1e-5)
    assert second["distill_sum"] > 1e-6
    start = _checkpoint(weights)["state_dict"]
    for k, v in trainer.teacher.state_dict().items():
        assert torch.equal(v, start[k].to(v.dtype)), k
    for k, v in trainer.module.state_dict().items():
        if k.endswith(("running_mean", "running_var")):
            assert torch.equal(v, start[k].to(v.dtype)), k

    heads = trainer.module.pts_bbox_head.task_decoders["3dod"].task_heads[0]
    with torch.no_grad():
        heads.heatmap[-1].bias.add_(1.0)
        heads.vel[-1].bias.add_(3.0)
    trainer.module.eval()
    trainer.module.zero_grad(set_to_none=True)
    _, scaled = forward_losses(trainer.module, cfg, batch, device, teacher=trainer.teacher, distill_weight=2.5)
    assert float(scaled["distill.3dod.task0.loss_heatmap"].detach()) > 1e-3
    distill_total = sum(v for k, v in scaled.items() if k.startswith("distill.") and "loss" in k)
    distill_total.backward()
    assert float(heads.heatmap[-1].bias.grad.abs().sum()) > 0
    assert heads.vel[-1].bias.grad is None or float(heads.vel[-1].bias.grad.abs().sum()) == 0.0


def test_make_teacher_is_a_frozen_copy(tmp_path):
    cfg, ds, weights = _trained_toy_weights(tmp_path)
    trainer = Trainer(cfg, _args(tmp_path / "b", "--max-iters", "1", "--init-from", str(weights)), dataset=ds,
                      collate_fn=fake_collate)
    assert trainer.teacher is None
    teacher = make_teacher(trainer.module)
    assert not teacher.training and not any(p.requires_grad for p in teacher.parameters())
    with torch.no_grad():
        next(trainer.module.parameters()).add_(1.0)
    assert not torch.equal(next(teacher.parameters()), next(trainer.module.parameters()))
