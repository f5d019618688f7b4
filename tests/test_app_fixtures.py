"""A tiny in-memory dataset with the BEVerseDataset interface (scenes, load_sample, items, meta) for the studio
tests, plus helpers to run the studio servers on loopback. Imported by the other test_app*/test_viewers* files."""
from __future__ import annotations

import socket
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from beverse.config import CAMERA_NAMES, get_config
from beverse.testing import nuscenes_like_rig

STORED_SIZE = (396, 704)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FakeDataset:
    """``n_scenes`` scenes of ``n_samples`` keyframes; deterministic per token. Depth PNGs (uint16 mm) are written
    under ``root`` for the present frame of each sample when ``root`` is given."""

    def __init__(self, cfg_name: str = "nano", n_scenes: int = 2, n_samples: int = 4, root: Path | None = None):
        self.cfg = get_config(cfg_name)
        self.root = root
        self._scenes = [(f"scene-tok-{s}", f"scene-{s:04d}", [f"sample-{s}-{i}" for i in range(n_samples)])
                        for s in range(n_scenes)]
        self._tokens = [t for _, _, toks in self._scenes for t in toks]
        self.loads = 0

    @property
    def scenes(self) -> list[tuple[str, str, list[str]]]:
        return [(a, b, list(c)) for a, b, c in self._scenes]

    @property
    def sample_tokens(self) -> list[str]:
        return list(self._tokens)

    def index_of(self, token: str) -> int:
        return self._tokens.index(token)

    def _scene_of(self, token: str) -> tuple[str, str, list[str], int]:
        for st, name, toks in self._scenes:
            if token in toks:
                return st, name, toks, toks.index(token)
        raise KeyError(token)

    def _images(self, token: str) -> torch.Tensor:
        g = torch.Generator().manual_seed(abs(hash(token)) % (2 ** 31))
        h, w = self.cfg.image_encoder.image_size
        low = torch.rand(len(CAMERA_NAMES), 3, h // 8, w // 8, generator=g)
        img = torch.nn.functional.interpolate(low, size=(h, w), mode="bilinear", align_corners=False)
        mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
        std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
        return (img - mean) / std

    def _depth_paths(self, token: str) -> dict[str, str | None]:
        if self.root is None:
            return {c: None for c in CAMERA_NAMES}
        out = {}
        for ci, cam in enumerate(CAMERA_NAMES):
            path = self.root / "depth" / cam / f"{token}.png"
            if not path.exists():
                path.parent.mkdir(parents=True, exist_ok=True)
                h, w = STORED_SIZE
                rows = np.arange(h, dtype=np.float32)[:, None].repeat(w, 1)
                depth_m = np.where(rows > h / 2, 4.0 + 30.0 * (h - rows) / h, 0.0) + ci  # ground-plane-like
                cv2.imwrite(str(path), (depth_m * 1000.0).astype(np.uint16))
            out[cam] = str(path)
        return out

    def load_sample(self, token: str) -> dict[str, Any]:
        st, name, toks, i = self._scene_of(token)
        self.loads += 1
        s, f = self.cfg.receptive_field, self.cfg.receptive_field + self.cfg.n_future
        window = [toks[k] if 0 <= k < len(toks) else None for k in range(i - s + 1, i + self.cfg.n_future + 1)]
        rig = nuscenes_like_rig(self.cfg.image_encoder.image_size, STORED_SIZE)
        item: dict[str, Any] = {k: v.expand(s, *v.shape).clone() for k, v in rig.items()}
        item["imgs"] = torch.stack([self._images(window[k] or token) for k in range(s)])
        ego = torch.zeros(f, 6)
        valid = torch.tensor([t is not None for t in window])
        ego[valid, 0] = 2.0
        item["future_egomotions"] = ego
        item["img_is_valid"] = valid
        item["has_invalid_frame"] = bool((~valid).any())
        item["aug_transform"] = torch.eye(4)
        item["gt_boxes"] = torch.tensor([[10.0, 2.0, -1.0, 1.9, 4.5, 1.6, 0.3, 2.0, 0.0],
                                         [-8.0, -5.0, -1.0, 0.7, 0.7, 1.8, 0.0, 0.0, 0.5]])
        item["gt_labels"] = torch.tensor([0, 8])
        mg = self.cfg.head.map.grid
        sem = torch.zeros(mg.nx[1], mg.nx[0], dtype=torch.long)
        sem[mg.nx[1] // 2 - 3: mg.nx[1] // 2 + 3, :] = 1
        sem[:, 20:26] = 3
        item["semantic_indices"] = sem
        mo = self.cfg.head.motion.grid
        t = 1 + self.cfg.n_future
        item["motion_segmentation"] = torch.zeros(t, mo.nx[1], mo.nx[0], dtype=torch.long)
        item["motion_instance"] = torch.zeros(t, mo.nx[1], mo.nx[0], dtype=torch.long)
        item["meta"] = {"sample_token": token, "scene_token": st, "scene_name": name,
                        "timestamp": 1_533_151_603_000_000 + i * 500_000,
                        "image_paths": [{c: f"/nonexistent/{c}.jpg" for c in CAMERA_NAMES}] * s,
                        "depth_paths": [self._depth_paths(token)] * s, "frame_tokens": window}
        return item


def _resolve_buffers(obj, buffers):
    """Replace viser's ``{"__binary_index": i, "dtype": ...}`` placeholders by numpy arrays (flat)."""
    if isinstance(obj, dict):
        if "__binary_index" in obj and "dtype" in obj:
            return np.frombuffer(buffers[obj["__binary_index"]], dtype=np.dtype(obj["dtype"]))
        return {k: _resolve_buffers(v, buffers) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_resolve_buffers(v, buffers) for v in obj]
    return obj


class ViserWsClient:
    """A raw viser websocket client standing in for a browser tab (own thread + asyncio loop).

    Frames: ``[u64 len(msgpack)] [u64 len(zstd)] [zstd(msgpack {"messages": [...]})] [buffers]`` (see the viewer
    notes); every decoded message dict is appended to ``messages``.
    """

    def __init__(self, port: int) -> None:
        import asyncio
        import threading

        self.port = port
        self.messages: list[dict] = []
        self._cv = threading.Condition()
        self._loop = asyncio.new_event_loop()
        self._ws = None
        self._closed = False
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._thread.start()
        self._call(self._connect())

    def _call(self, coro, timeout: float = 30.0):
        import asyncio

        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout)

    async def _connect(self) -> None:
        import asyncio

        import viser
        import websockets

        self._ws = await websockets.connect(f"ws://127.0.0.1:{self.port}",
                                            subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
        self._reader = asyncio.ensure_future(self._read())
        await self.send_async({"type": "ViewerCameraMessage", "wxyz": [1, 0, 0, 0], "position": [-20, -20, 30],
                               "fov": 1.0, "near": 0.01, "far": 1000.0, "image_height": 600, "image_width": 960,
                               "look_at": [0, 0, 0], "up_direction": [0, 0, 1]})

    async def _read(self) -> None:
        import msgspec
        import zstandard

        dec = zstandard.ZstdDecompressor()
        try:
            async for raw in self._ws:
                if not isinstance(raw, bytes) or len(raw) < 16:
                    continue
                n_inner, n_comp = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
                payload = msgspec.msgpack.decode(dec.decompress(raw[16:16 + n_comp], max_output_size=n_inner))
                if not isinstance(payload, dict):
                    continue
                buffers, offset = [], 16 + n_comp
                for length in payload.get("binaryBufferLengths", ()):
                    offset += (8 - offset % 8) % 8
                    buffers.append(raw[offset:offset + length])
                    offset += length
                msgs = [_resolve_buffers(m, buffers) for m in payload.get("messages", [])]
                with self._cv:
                    self.messages.extend(m for m in msgs if isinstance(m, dict))
                    self._cv.notify_all()
        except Exception:
            pass

    async def send_async(self, msg: dict) -> None:
        import msgspec

        await self._ws.send(msgspec.msgpack.encode(msg))

    def send(self, msg: dict) -> None:
        self._call(self.send_async(msg))

    def wait_for(self, pred, timeout: float = 60.0, start: int = 0) -> dict:
        """First message (index >= start) with ``pred(msg)`` true; raises TimeoutError."""
        import time

        t0 = time.monotonic()
        with self._cv:
            while True:
                for m in self.messages[start:]:
                    if pred(m):
                        return m
                left = timeout - (time.monotonic() - t0)
                if left <= 0:
                    raise TimeoutError("no matching viser message")
                self._cv.wait(left)

    def settle(self, quiet: float = 0.5, timeout: float = 60.0) -> None:
        """Wait until no message arrived for ``quiet`` seconds (the server-side work is done first)."""
        import time

        t0 = time.monotonic()
        n = -1
        while time.monotonic() - t0 < timeout:
            with self._cv:
                cur = len(self.messages)
            if cur == n:
                return
            n = cur
            time.sleep(quiet)

    def gui(self, label: str) -> dict:
        """The GUI creation message whose props carry ``label``."""
        return self.wait_for(lambda m: m.get("type", "").startswith("Gui") and
                             (m.get("props") or {}).get("label") == label)

    def set_value(self, label: str, value) -> None:
        self.send({"type": "GuiUpdateMessage", "uuid": self.gui(label)["uuid"], "updates": {"value": value}})

    def close(self) -> None:
        async def _close():
            await self._ws.close()
        try:
            self._call(_close(), timeout=5)
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=5)


def primed_model(cfg_name: str = "nano", seed: int = 0):
    """A seeded random-weight model whose decoder biases make every output non-trivial: confident car boxes
    (group 0), vehicle foreground with instance centres (hence trajectories), the other groups silent."""
    from beverse.model.beverse import BEVerse

    torch.manual_seed(seed)
    model = BEVerse(get_config(cfg_name)).eval()
    dec = model.pts_bbox_head.task_decoders
    with torch.no_grad():
        for g, head in enumerate(dec["3dod"].task_heads):
            head.heatmap[-1].bias.fill_(1.0 if g == 0 else -4.0)
        m = dec["motion"].task_heads
        m["segmentation"][-1].bias.copy_(torch.tensor([-3.0, 3.0]))
        m["instance_center"][-1].bias.fill_(1.0)
    return model


class BackboneImages:
    """Images through the image backbone (a forward pre-hook on ``img_backbone``)."""

    def __init__(self, model) -> None:
        self.images = 0
        self._h = model.img_backbone.register_forward_pre_hook(self._count)

    def _count(self, _module, args) -> None:
        self.images += int(args[0].shape[0])

    def remove(self) -> None:
        self._h.remove()


def two_predicted_frames(root: Path) -> list:
    """Studio frames of keyframes 1 and 2 of the fake dataset written under ``root`` (primed nano, random weights):
    a scene start and the next keyframe, what the rerun logging tests record."""
    from app.dataset_view import DatasetView
    from app.session import ModelSession

    session = ModelSession(primed_model(), DatasetView(FakeDataset(root=root / "data")), random_weights=True)
    return [session.predict(t).frame for t in ("sample-0-1", "sample-0-2")]
