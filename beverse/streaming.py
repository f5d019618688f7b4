"""The streamed forward (docs/PAPER_TO_CODE.md §7.2): BEVerse over a sequence of keyframes with each input frame's BEV cached.

The S input frames of a keyframe are keyframes t-S+1 .. t of its scene. Each frame's BEV depends only on that
frame's own 6 images and calibration (image-view encoder -> lift -> splat, in that frame's own ego frame), so it is
computed once per frame and cached under the frame's key: predicting the next keyframe encodes 6 images, not 6 S.
The temporal model then fuses the stacked frames into the present BEV; each task's grid sampler + decoder runs
from the cached present BEV (and the cached shared task feature), so a grid change re-runs only that task.

This is the one streaming implementation: the studio (``app.session``), ``beverse record``, ``beverse eval`` and the
benchmarks use :class:`StreamingForward` (``beverse eval`` through :meth:`StreamingForward.forward_batch`). Its
results equal ``BEVerse.forward`` on the same batch, bit for bit on the CPU for the reference modules
(``tests/test_pipeline_streaming.py``); the fused inference model convolves one frame's 6 images at a time instead
of all S x 6, which can change the last float32 bits of its outputs, not the evaluation metrics
(``tests/test_pipeline_eval.py``).

Cache validity: a frame key must identify the frame's images *and* calibration (a sample token of an eval-mode
dataset does; a training item with random image-view or BEV augmentation does not: do not stream those).
A sample key identifies the sample's frames and ego motion (its token). Tensors are moved to the model's device;
cached values stay there.
"""
from __future__ import annotations

import contextlib
import dataclasses
import enum
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Hashable, Mapping, Sequence

import torch

from beverse.cache import DEFAULT_CACHE_BYTES, ByteLRU
from beverse.config import BEVGrid
from beverse.model.beverse import BEVerse, StageOutputs
from beverse.model.view_transformer import CameraGeometry

CALIBRATION_KEYS = ("rots", "trans", "intrins", "post_rots", "post_trans")


class Kind(enum.Enum):
    """What a cache entry of the streamed forward holds (the first element of its key)."""

    DEPTH = "depth"  # (depth [N, D, fH, fW], context [N, C, fH, fW]) of one frame
    BEV_FRAME = "bev_frame"  # [C, H, W] of one frame, in its own ego frame
    PRESENT_BEV = "present_bev"  # [1, C, H, W] of one sample and (align, temporal)
    SHARED_FEATURE = "shared_feature"  # [1, C', H, W] (shared-feature heads) or None
    HEAD = "head"  # decoder output of one task on one grid


@dataclass(frozen=True)
class FrameInput:
    """One input frame: ``key`` identifies its images and calibration; ``imgs`` ``[N, 3, H, W]`` ImageNet-
    normalised network-input images; ``cams`` calibration with leading dims ``[N]``."""

    key: Hashable
    imgs: torch.Tensor
    cams: CameraGeometry


@dataclass(frozen=True)
class TemporalInputs:
    """Per-sample inputs of the temporal model: ``future_egomotions [F, 6]``, ``img_is_valid [F]`` (or None),
    ``aug_transform [4, 4]`` (or None). Unbatched."""

    future_egomotions: torch.Tensor
    img_is_valid: torch.Tensor | None = None
    aug_transform: torch.Tensor | None = None

    @staticmethod
    def of_item(item: Mapping[str, Any]) -> "TemporalInputs":
        def opt(k: str) -> torch.Tensor | None:
            return torch.as_tensor(item[k]) if item.get(k) is not None else None
        return TemporalInputs(torch.as_tensor(item["future_egomotions"]).float(), opt("img_is_valid"),
                              None if item.get("aug_transform") is None else torch.as_tensor(item["aug_transform"]).float())


def item_frames(item: Mapping[str, Any], frame_keys: Sequence[Hashable]) -> list[FrameInput]:
    """The input frames of an unbatched dataset item (``imgs [S, N, 3, H, W]``, calibration ``[S, N, ...]``),
    frame ``s`` under ``frame_keys[s]``."""
    imgs = torch.as_tensor(item["imgs"])
    if imgs.dim() != 5 or len(frame_keys) != imgs.shape[0]:
        raise ValueError(f"item imgs must be [S, N, 3, H, W] with one key per frame; got {tuple(imgs.shape)} and "
                         f"{len(frame_keys)} keys")
    cal = [torch.as_tensor(item[k]).float() for k in CALIBRATION_KEYS]
    return [FrameInput(key, imgs[s].float(), CameraGeometry(*(c[s] for c in cal))) for s, key in enumerate(frame_keys)]


def frame_keys_of(meta: Mapping[str, Any], n_frames: int) -> list[str]:
    """Input-frame keys of a dataset item from its meta: ``frame_tokens[:n_frames]`` with a frame outside the scene
    (``None``: the dataset repeats the present cameras there) keyed by the present ``sample_token``."""
    present = str(meta["sample_token"])
    tokens = list(meta.get("frame_tokens") or [])[:n_frames]
    if len(tokens) != n_frames:
        raise ValueError(f"meta frame_tokens has {len(tokens)} input frames, the model takes {n_frames}")
    return [present if t is None else str(t) for t in tokens]


@dataclass
class StreamCounters:
    """Work done by a :class:`StreamingForward` since it was made."""

    images_encoded: int = 0
    bev_frames_computed: int = 0
    temporal_runs: int = 0
    shared_encoder_runs: int = 0
    decoder_runs: dict[str, int] = field(default_factory=dict)

    def snapshot(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["decoder_runs"] = dict(self.decoder_runs)
        return d


class StageClock:
    """``with StageClock(timings, name):`` adds the block's seconds to ``timings[name]`` (nothing when None)."""

    def __init__(self, timings: dict[str, float] | None, name: str) -> None:
        self.timings, self.name = timings, name

    def __enter__(self) -> None:
        self.t0 = time.perf_counter()

    def __exit__(self, *exc: object) -> None:
        if self.timings is not None:
            self.timings[self.name] = self.timings.get(self.name, 0.0) + time.perf_counter() - self.t0


class StreamingForward:
    """BEVerse stages with a byte-bounded cache of every per-frame and per-sample result. One thread at a time.

    ``cache`` may be shared with other users (keys start with a :class:`Kind`); ``autocast`` is an optional
    context-manager factory entered around every model call (e.g. ``LoadedModel.autocast``).
    """

    def __init__(self, model: BEVerse, cache: ByteLRU | None = None, cache_bytes: int = DEFAULT_CACHE_BYTES,
                 autocast: Callable[[], contextlib.AbstractContextManager] | None = None) -> None:
        self.model = model
        self.cache = cache if cache is not None else ByteLRU(cache_bytes)
        self.autocast = autocast or contextlib.nullcontext
        self.counters = StreamCounters(decoder_runs={t: 0 for t in model.pts_bbox_head.tasks})

    @property
    def device(self) -> torch.device:
        p = next(self.model.parameters(), None)
        return p.device if p is not None else torch.device("cpu")

    @property
    def n_frames(self) -> int:
        return self.model.cfg.receptive_field

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(self.model.pts_bbox_head.tasks)

    def default_grids(self) -> dict[str, BEVGrid]:
        return dict(self.model.pts_bbox_head.default_grids())

    # -- per frame --------------------------------------------------------------------------------------------
    def _cams(self, frame: FrameInput) -> CameraGeometry:
        """Calibration of one frame as ``[1, 1, N, ...]`` on the model's device."""
        d = self.device
        return CameraGeometry(*(getattr(frame.cams, k).to(d)[None, None] for k in CALIBRATION_KEYS))

    def lift(self, frame: FrameInput, timings: dict[str, float] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Depth distributions ``[N, D, fH, fW]`` and context ``[N, C, fH, fW]`` of one frame (cached)."""
        def compute() -> tuple[torch.Tensor, torch.Tensor]:
            imgs = frame.imgs.to(self.device)[None]
            with torch.inference_mode(), self.autocast():
                with StageClock(timings, "image_encoder"):
                    feats = self.model.image_view_encoder(imgs)[0]
                self.counters.images_encoded += imgs.shape[1]
                with StageClock(timings, "view_transformer"):
                    return self.model.lift(feats)
        return self.cache.cached((Kind.DEPTH, frame.key), compute)

    def bev_frame(self, frame: FrameInput, timings: dict[str, float] | None = None) -> torch.Tensor:
        """BEV ``[C, H, W]`` of one frame in its own ego frame (cached)."""
        def compute() -> torch.Tensor:
            depth, context = self.lift(frame, timings)
            with torch.inference_mode(), self.autocast(), StageClock(timings, "view_transformer"):
                bev = self.model.splat(depth[None, None], context[None, None], self._cams(frame))[0, 0]
            self.counters.bev_frames_computed += 1
            return bev
        return self.cache.cached((Kind.BEV_FRAME, frame.key), compute)

    # -- per sample -------------------------------------------------------------------------------------------
    def present(self, key: Hashable, frames: Sequence[FrameInput], temporal_inputs: TemporalInputs,
                align: bool = True, temporal: bool = True, timings: dict[str, float] | None = None,
                cache_outputs: bool = True) -> StageOutputs:
        """Stages up to the present BEV of one sample (``key``: its token; ``frames`` oldest first, present last).

        Returns ``bev_frames [1, S, C, H, W]``, ``present_bev [1, C, H, W]``, ``shared_feature`` and the present
        frame's ``depth`` / ``context`` as ``[1, 1, N, ...]``; ``grids`` the trained grids.
        """
        if len(frames) != self.n_frames:
            raise ValueError(f"the model takes {self.n_frames} input frames, got {len(frames)}")
        bev_frames = torch.stack([self.bev_frame(f, timings) for f in frames])[None]
        depth, context = self.lift(frames[-1], timings)
        out = StageOutputs(depth=depth[None, None], context=context[None, None], bev_frames=bev_frames,
                           grids=self.default_grids())
        d = self.device

        def present_bev() -> torch.Tensor:
            ti = temporal_inputs
            with torch.inference_mode(), self.autocast(), StageClock(timings, "temporal"):
                bev = self.model.spatio_temporal(
                    bev_frames, ti.future_egomotions.to(d)[None],
                    None if ti.img_is_valid is None else ti.img_is_valid.to(d)[None],
                    None if ti.aug_transform is None else ti.aug_transform.to(d)[None], align=align, temporal=temporal)
            self.counters.temporal_runs += 1
            return bev

        def shared() -> torch.Tensor | None:
            head = self.model.pts_bbox_head
            if not head.cfg.shared_feature:
                return None
            with torch.inference_mode(), self.autocast(), StageClock(timings, "task_encoder"):
                feat = head.encode_shared(out.present_bev)
            self.counters.shared_encoder_runs += 1
            return feat

        skey = (key, bool(align), bool(temporal))
        run = self.cache.cached if cache_outputs else (lambda _k, fn: fn())
        out.present_bev = run((Kind.PRESENT_BEV,) + skey, present_bev)
        out.shared_feature = run((Kind.SHARED_FEATURE,) + skey, shared)
        return out

    def head(self, key: Hashable, out: StageOutputs, task: str, grid: BEVGrid, align: bool = True,
             temporal: bool = True, timings: dict[str, float] | None = None, cache_outputs: bool = True) -> Any:
        """Decoder output of one task on ``grid`` from ``out.present_bev`` / ``out.shared_feature`` (of
        :meth:`present` with the same key and switches); cached by (key, align, temporal, task, grid)."""
        def decode() -> Any:
            scratch = StageOutputs(present_bev=out.present_bev, shared_feature=out.shared_feature)
            with torch.inference_mode(), self.autocast():
                self.model.decode(scratch, {task: grid}, tasks=(task,))
            if timings is not None:
                for name, sec in scratch.timings.items():
                    timings[name] = timings.get(name, 0.0) + sec
            self.counters.decoder_runs[task] = self.counters.decoder_runs.get(task, 0) + 1
            return scratch.outputs[task]
        if not cache_outputs:
            return decode()
        return self.cache.cached((Kind.HEAD, key, bool(align), bool(temporal), task, grid), decode)

    def forward(self, key: Hashable, frames: Sequence[FrameInput], temporal_inputs: TemporalInputs,
                grids: Mapping[str, BEVGrid] | None = None, align: bool = True, temporal: bool = True,
                tasks: Sequence[str] | None = None, timings: dict[str, float] | None = None,
                cache_outputs: bool = True) -> StageOutputs:
        """Every stage of one sample, batch 1 (``out.depth`` holds the present frame only). ``grids`` overrides
        the trained grid of some tasks; ``cache_outputs=False`` caches the per-frame results only."""
        out = self.present(key, frames, temporal_inputs, align, temporal, timings, cache_outputs)
        out.grids = {**self.default_grids(), **(grids or {})}
        for task in tasks or self.tasks:
            out.outputs[task] = self.head(key, out, task, out.grids[task], align, temporal, timings, cache_outputs)
        if timings is not None:
            out.timings = dict(timings)
        return out

    def forward_item(self, item: Mapping[str, Any], frame_keys: Sequence[Hashable] | None = None,
                     **kwargs: Any) -> StageOutputs:
        """:meth:`forward` of an unbatched dataset item (keys from its meta unless given; key = present key)."""
        keys = list(frame_keys) if frame_keys is not None else frame_keys_of(item["meta"], self.n_frames)
        return self.forward(keys[-1], item_frames(item, keys), TemporalInputs.of_item(item), **kwargs)

    def forward_batch(self, batch: Mapping[str, Any], frame_keys: Sequence[Sequence[Hashable]] | None = None,
                      grids: Mapping[str, BEVGrid] | None = None) -> StageOutputs:
        """A collated batch (``imgs [B, S, N, 3, H, W]``, ``meta`` list), one sample after the other with the
        per-frame cache (eval over consecutive keyframes): decoder outputs concatenated along the batch dim, as
        ``BEVerse.forward`` returns them. Only per-frame results are cached."""
        b = batch["imgs"].shape[0]
        keys = frame_keys or [frame_keys_of(m, self.n_frames) for m in batch["meta"]]
        outs = []
        for i in range(b):
            item = {k: batch[k][i] for k in (*CALIBRATION_KEYS, "imgs", "future_egomotions")}
            for k in ("img_is_valid", "aug_transform"):
                if batch.get(k) is not None:
                    item[k] = batch[k][i]
            outs.append(self.forward_item(item, keys[i], grids=grids, cache_outputs=False))
        return StageOutputs(depth=torch.cat([o.depth for o in outs]), context=torch.cat([o.context for o in outs]),
                            bev_frames=torch.cat([o.bev_frames for o in outs]),
                            present_bev=torch.cat([o.present_bev for o in outs]),
                            shared_feature=None if outs[0].shared_feature is None else
                            torch.cat([o.shared_feature for o in outs]),
                            outputs={t: _cat([o.outputs[t] for o in outs]) for t in outs[0].outputs},
                            grids=dict(outs[0].grids))


def _cat(values: list[Any]) -> Any:
    """Concatenate nested decoder outputs (tensors, lists / tuples, dicts of them) along dim 0."""
    first = values[0]
    if isinstance(first, torch.Tensor):
        return torch.cat(values)
    if isinstance(first, dict):
        return {k: _cat([v[k] for v in values]) for k in first}
    if isinstance(first, (list, tuple)):
        return type(first)(_cat([v[i] for v in values]) for i in range(len(first)))
    return first
