"""Output distillation from the starting weights during a fine-tune (a training aid, not in BEVerse).

Learning without Forgetting (Li and Hoiem, ECCV 2016) applied to ``beverse train --distill-from``: a frozen copy of
the starting model (the *teacher*) decodes the same BEV frames as the model being fine-tuned (the *student*), and
the student's detection boxes (heatmap, offset, height, size, heading) and semantic map are pulled towards the
teacher's while the task losses train as usual. What the fine-tune is meant to teach - the detection velocities
(``vel``) and everything of the motion head, which are not distilled - can then change the shared features (the
temporal model and the task-feature encoders) only in ways the distilled outputs do not see. Why the demo model
needs this: docs/DEMO_MODEL_DEFECTS.md, section 1 (its velocities need the shared task-feature encoder to train,
and that cost the detection ~0.035 held-out mAP without an anchor).

The teacher runs from the student's per-frame BEV maps (``StageOutputs.bev_frames``), so the image encoder and
the view transformer run once; with them frozen (``--train-only temporal_model --train-only pts_bbox_head``) these
are exactly the maps the teacher computes itself. It runs the spatio-temporal fusion and the detection and map
decoders only, without autograd, in eval mode.
"""
from __future__ import annotations

import copy
from typing import Any, Mapping

import torch
import torch.nn.functional as F

from beverse.batch import AUG_TRANSFORM, FUTURE_EGOMOTIONS, IMG_IS_VALID
from beverse.losses import BBOX_LOSS_WEIGHT, HEATMAP, TASK_DET, TASK_MAP
from beverse.model.beverse import BEVerse, StageOutputs

DISTILLED_BOX_HEADS: tuple[str, ...] = ("reg", "height", "dim", "rot")
"""Detection regression sub-heads held to the teacher; ``vel`` is left to the task loss (what a velocity fine-tune
teaches)."""
DISTILLED_TASKS: tuple[str, ...] = (TASK_DET, TASK_MAP)
"""Decoders the teacher runs; the motion head (whose flow a velocity fine-tune teaches too) is not distilled."""
PREFIX = "distill"
"""Loss names are ``distill.<task>.<name>`` (they contain "loss", so the trainer sums them)."""


def make_teacher(model: BEVerse) -> BEVerse:
    """A frozen deep copy of ``model`` (eval mode, no gradients): the starting weights of the fine-tune."""
    teacher = copy.deepcopy(model).eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    return teacher


@torch.no_grad()
def teacher_outputs(teacher: BEVerse, student: StageOutputs, batch: Mapping[str, Any]) -> dict[str, Any]:
    """The teacher's detection and map outputs on the student's per-frame BEV maps ``student.bev_frames``
    ``[B, S, C, H, W]`` (each frame in its own ego frame; aligned here by the batch's ego-motion and BEV
    augmentation, as in the student's forward). Returns ``{"3dod": [per group dict], "map": [B, C, H, W]}``."""
    if student.bev_frames is None:
        raise ValueError("the student's forward kept no BEV frames (stop_after before BEV_FRAMES?)")
    out = StageOutputs(bev_frames=student.bev_frames.detach())
    out.present_bev = teacher.spatio_temporal(out.bev_frames, batch[FUTURE_EGOMOTIONS], batch.get(IMG_IS_VALID),
                                              batch.get(AUG_TRANSFORM))
    tasks = tuple(t for t in DISTILLED_TASKS if t in teacher.pts_bbox_head.tasks)
    teacher.decode(out, tasks=tasks)
    return out.outputs


def _binary_kl(student_logits: torch.Tensor, teacher_p: torch.Tensor) -> torch.Tensor:
    """Elementwise KL(Bernoulli(teacher_p) || Bernoulli(sigmoid(student_logits))) >= 0, zero where they agree."""
    cross = F.binary_cross_entropy_with_logits(student_logits, teacher_p, reduction="none")
    entropy = F.binary_cross_entropy(teacher_p, teacher_p, reduction="none")
    return cross - entropy


def distillation_losses(student: Mapping[str, Any], teacher: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """Unweighted distillation losses of the student's outputs against the teacher's (float32 outputs).

    Detection, per task group g (heatmaps ``[B, n_cls, H, W]`` logits, boxes on the detection grid):
    ``3dod.task{g}.loss_heatmap``: binary KL of the class heatmaps, summed over cells and classes and divided by the
    teacher's heat mass (sum of its probabilities, at least 1; a per-object normalisation like CenterPoint's focal
    loss over positives); ``3dod.task{g}.loss_box``: L1 of the ``reg, height, dim, rot`` channels, weighted per cell
    by the teacher's highest class probability there (so the background does not dominate) and normalised by the
    sum of the weights, times CenterPoint's box weight 0.25. Map (``[B, C, H, W]`` logits):
    ``map.loss_semantic_seg``: KL(teacher softmax || student softmax) per cell, averaged over cells.
    """
    out: dict[str, torch.Tensor] = {}
    if TASK_DET in teacher:
        for g, (s, t) in enumerate(zip(student[TASK_DET], teacher[TASK_DET])):
            t_heat = torch.sigmoid(t[HEATMAP])
            mass = t_heat.sum().clamp(min=1.0)
            out[f"{TASK_DET}.task{g}.loss_heatmap"] = _binary_kl(s[HEATMAP], t_heat).sum() / mass
            weight = t_heat.amax(dim=1, keepdim=True)  # [B, 1, H, W]
            l1 = sum((s[k] - t[k]).abs().sum(dim=1, keepdim=True) for k in DISTILLED_BOX_HEADS)
            out[f"{TASK_DET}.task{g}.loss_box"] = (BBOX_LOSS_WEIGHT * (l1 * weight).sum()
                                                    / weight.sum().clamp(min=1e-4))
    if TASK_MAP in teacher:
        kl = F.kl_div(F.log_softmax(student[TASK_MAP], dim=1), F.log_softmax(teacher[TASK_MAP], dim=1),
                      reduction="none", log_target=True)
        out[f"{TASK_MAP}.loss_semantic_seg"] = kl.sum(dim=1).mean()
    return out


def scaled_distillation_losses(student: Mapping[str, Any], teacher: Mapping[str, Any],
                               weight: float) -> dict[str, torch.Tensor]:
    """``{"distill.<name>": weight x loss}`` plus the detached ``"distill_sum"`` logging entry."""
    scaled = {f"{PREFIX}.{k}": weight * v for k, v in distillation_losses(student, teacher).items()}
    if scaled:
        scaled[f"{PREFIX}_sum"] = torch.stack([v.detach().reshape(()) for v in scaled.values()]).sum()
    return scaled
