"""The studio's view of a dataset: scenes, keyframe order, the input-frame tokens of a sample, item loading.

Works with :class:`beverse.data.dataset.BEVerseDataset` (``.scenes`` as ``(token, name, sample_tokens)``,
``load_sample``, items whose ``meta["frame_tokens"]`` lists the window) and with any object offering the same.
"""
from __future__ import annotations

from typing import Any, Protocol, Sequence

import torch

from beverse.data.nuscenes import DataError
from viewers.backend import SceneSummary

CHECKED_INPUTS = ("imgs", "rots", "trans", "intrins", "post_rots", "post_trans")
"""Model inputs of an item that must be finite (a NaN there poisons every output)."""


class UnknownToken(KeyError):
    """A scene or sample token that the dataset does not hold."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "unknown token"


class UnusableSample(ValueError):
    """A sample the dataset cannot turn into model input (a missing / corrupt file, a broken calibration); the
    message names the sample and the file or input at fault. Other samples are not affected."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "unusable sample"


def check_item(token: str, item: dict[str, Any]) -> None:
    """Raise :class:`UnusableSample` if a model input of ``item`` is not finite or an intrinsic matrix is singular."""
    for key in CHECKED_INPUTS:
        if key not in item:
            continue
        value = torch.as_tensor(item[key])
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise UnusableSample(f"sample {token!r} is unusable: its {key} contain NaN or Inf")
    if "intrins" in item:
        k = torch.as_tensor(item["intrins"]).double()
        det = torch.linalg.det(k.reshape(-1, 3, 3))
        if not bool((det.abs() > 1e-9).all()):
            raise UnusableSample(f"sample {token!r} is unusable: a camera intrinsic matrix is singular")


class SampleSource(Protocol):
    """The dataset interface the studio relies on."""

    @property
    def scenes(self) -> Sequence[tuple[str, str, Sequence[str]]]: ...

    def load_sample(self, sample_token: str) -> dict[str, Any]: ...


class DatasetView:
    """Scene / sample lookups over a :class:`SampleSource`."""

    def __init__(self, dataset: SampleSource) -> None:
        self.dataset = dataset
        self._scenes = [SceneSummary(name=str(name), token=str(tok), sample_tokens=tuple(str(t) for t in samples))
                        for tok, name, samples in dataset.scenes]
        self._by_token = {s.token: s for s in self._scenes}
        self._by_name = {s.name: s for s in self._scenes}
        self._where: dict[str, tuple[SceneSummary, int]] = {}
        for s in self._scenes:
            for i, t in enumerate(s.sample_tokens):
                self._where[t] = (s, i)

    def scenes(self) -> list[SceneSummary]:
        return list(self._scenes)

    def scene(self, token_or_name: str) -> SceneSummary:
        """A scene by token or by name; raises :class:`UnknownToken`."""
        scene = self._by_token.get(token_or_name) or self._by_name.get(token_or_name)
        if scene is None:
            raise UnknownToken(f"unknown scene {token_or_name!r}")
        return scene

    def has_sample(self, token: str) -> bool:
        return token in self._where

    def locate(self, token: str) -> tuple[SceneSummary, int]:
        """(scene, index in scene) of a sample; raises :class:`UnknownToken`."""
        try:
            return self._where[token]
        except KeyError:
            raise UnknownToken(f"unknown sample {token!r}") from None

    def frame_tokens(self, token: str, n_frames: int) -> list[str]:
        """Tokens of the ``n_frames`` input frames of a sample (oldest first, present last); a past frame outside
        the scene is the present sample itself (the dataset then repeats the present cameras, docs/PAPER_TO_CODE.md §7.2)."""
        scene, i = self.locate(token)
        out = []
        for k in range(i - n_frames + 1, i + 1):
            out.append(scene.sample_tokens[k] if k >= 0 else token)
        return out

    def load(self, token: str) -> dict[str, Any]:
        """The dataset item of a sample (unbatched); raises :class:`UnknownToken` or :class:`UnusableSample`."""
        self.locate(token)
        try:
            item = self.dataset.load_sample(token)
        except DataError as exc:
            raise UnusableSample(f"sample {token!r} is unusable: {exc}") from exc
        check_item(token, item)
        return item
