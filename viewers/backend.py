"""What the viewers need from whoever runs the model (the app implements it; viewers never see HTTP)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

from beverse.config import BEVGrid
from viewers.frame import DepthProbe, StudioFrame


@dataclass(frozen=True)
class SceneSummary:
    """A scene: display name, token and its keyframe tokens in time order."""

    name: str
    token: str
    sample_tokens: tuple[str, ...]


@dataclass(frozen=True)
class FrameRequest:
    """Model switches of one prediction: ego-motion alignment, temporal fusion, per-task grid overrides."""

    align: bool = True
    temporal: bool = True
    grids: tuple[tuple[str, BEVGrid], ...] = field(default_factory=tuple)

    @staticmethod
    def with_grids(grids: dict[str, BEVGrid], align: bool = True, temporal: bool = True) -> "FrameRequest":
        return FrameRequest(align, temporal, tuple(sorted(grids.items())))

    def grid_dict(self) -> dict[str, BEVGrid]:
        return dict(self.grids)


class StudioBackend(Protocol):
    """Blocking, thread-safe calls (viser runs callbacks on its own thread pool)."""

    def scenes(self) -> list[SceneSummary]: ...

    def frame(self, token: str, request: FrameRequest) -> StudioFrame: ...

    def depth_probe(self, token: str, camera: str, u: float, v: float) -> DepthProbe: ...

    def prefetch(self, token: str, request: FrameRequest,
                 on_ready: Callable[[StudioFrame], None] | None = None) -> None:
        """Non-blocking hint: ``token`` is probably asked for next with ``request`` (the backend may compute it in
        the background, or ignore the hint); ``on_ready(frame)`` is called (on a backend thread) when it did."""
        ...

    def validate_grids(self, grids: dict[str, BEVGrid]) -> None:
        """Raise ``ValueError`` (with the reason) if a task grid cannot be used."""
        ...

    def trained_grids(self) -> dict[str, BEVGrid]:
        """Grid each task was trained on ("reset grids")."""
        ...

    def default_grids(self) -> dict[str, BEVGrid]:
        """The grids a new tab starts from (the studio default, ``PUT /api/grids``)."""
        ...

    def publish(self, client: str, frame: StudioFrame, score_threshold: float) -> None:
        """Queue ``frame`` for ``client``'s own rerun recording (non-blocking; only what changed is logged)."""
        ...

    def forget(self, client: str) -> None:
        """``client`` is gone: close its rerun recordings."""
        ...

    def bev_extent(self) -> BEVGrid:
        """The trained BEV of the view transformer (slider limits)."""
        ...

    def status_line(self) -> str:
        """One line for the GUI: checkpoint or "random weights", dataset."""
        ...
