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
