"""Test helpers for training / evaluation: a toy model config and a small deterministic fake dataset that yields
items in the layout of ``beverse.data.dataset.BEVerseDataset`` (the motion labels come from the real label code)."""
from __future__ import annotations

import dataclasses as dc
import math

import numpy as np
import torch
from torch.utils.data import Dataset

from beverse.config import CAMERA_NAMES, DET_GRID, BEVerseConfig, ResNetConfig, get_config
from beverse.data.dataset import collate
from beverse.data.labels import motion_labels

CAR, PEDESTRIAN, BARRIER = 0, 8, 5


def toy_config(name: str = "nano", motion_step: float = 4.0) -> BEVerseConfig:
    """``nano`` shrunk for 2 CPU cores: 64x160 images, narrow ResNet-18, 1.6 m BEV cells (64x64),
    15 depth bins, map grid 1.2 m (50x25), motion grid ``motion_step`` m (4 m: 25x25)."""
    cfg = get_config(name)
    grid = DET_GRID.with_resolution(1.6)
    head = cfg.head
    return dc.replace(
        cfg,
        image_encoder=dc.replace(cfg.image_encoder, image_size=(64, 160),
                                 backbone=ResNetConfig(depth=18, base_channels=16), neck_channels=32),
        view_transformer=dc.replace(cfg.view_transformer, grid=grid, dbound=(1.0, 60.0, 4.0), context_channels=16),
        head=dc.replace(
            head, in_channels=16,
            task_encoder=dc.replace(head.task_encoder, stage_channels=(16, 32, 64), out_channels=16),
            det=dc.replace(head.det, grid=grid, out_size_factor=16, share_conv_channels=16, head_conv=8),
            map=dc.replace(head.map, grid=head.map.grid.with_resolution(1.2)),
            motion=dc.replace(head.motion, grid=head.motion.grid.with_resolution(motion_step), latent_dim=4),
        ),
    )


def _rz(yaw: float) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


CAMERA_YAWS = {"CAM_FRONT_LEFT": 0.96, "CAM_FRONT": 0.0, "CAM_FRONT_RIGHT": -0.96, "CAM_BACK_LEFT": 1.92,
               "CAM_BACK": math.pi, "CAM_BACK_RIGHT": -1.92}
_CAM_TO_EGO_FRONT = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


class FakeBEVDataset(Dataset):
    """``n`` deterministic samples: random images, six surround cameras, a few boxes moving forward 1 m per frame
    (cars, a pedestrian and a barrier), a random map, motion labels from :func:`motion_labels`."""

    def __init__(self, cfg: BEVerseConfig, n: int = 2, seed: int = 0, invalid_past_every: int = 0) -> None:
        self.cfg, self.n, self.seed = cfg, n, seed
        self.invalid_past_every = invalid_past_every

    def __len__(self) -> int:
        return self.n

    def boxes(self, idx: int, frame: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """9-dim ego boxes (bottom z) and labels of sample ``idx`` at label frame ``frame``."""
        rng = np.random.default_rng(self.seed * 1000 + idx)
        n_cars = 2 + idx % 2
        xy = rng.uniform(-30, 30, size=(n_cars + 2, 2))
        xy[0] = rng.uniform(-8, 8, size=2)  # one vehicle near the ego (inside the central 30 m square)
        boxes = np.zeros((n_cars + 2, 9))
        boxes[:, :2] = xy
        boxes[:, 0] += frame * 1.0
        boxes[:, 2] = -1.5
        boxes[:n_cars, 3:6] = (6.0, 3.0, 1.8)  # van-sized: visible on coarse motion grids
        boxes[n_cars, 3:6] = (0.7, 0.7, 1.8)
        boxes[n_cars + 1, 3:6] = (0.5, 2.0, 1.0)
        boxes[:, 6] = rng.uniform(-math.pi, math.pi, size=n_cars + 2)
        boxes[:n_cars, 7] = 2.0
        labels = np.array([CAR] * n_cars + [PEDESTRIAN, BARRIER])
        return boxes, labels

    def get_cat_ids(self, idx: int) -> list[int]:
        return sorted(set(self.boxes(idx)[1].tolist()))

    def __getitem__(self, idx: int) -> dict:
        cfg = self.cfg
        g = torch.Generator().manual_seed(self.seed * 1000 + idx)
        s, n = cfg.receptive_field, len(CAMERA_NAMES)
        h, w = cfg.image_encoder.image_size
        rots = torch.stack([_rz(CAMERA_YAWS[c]) @ _CAM_TO_EGO_FRONT for c in CAMERA_NAMES]).expand(s, n, 3, 3)
        k = torch.tensor([[w / 2.0, 0.0, w / 2.0], [0.0, w / 2.0, h / 2.0], [0.0, 0.0, 1.0]])
        t_frames = 1 + cfg.n_future
        n_frames = s + t_frames - 1
        egomotion = torch.zeros(n_frames, 6)
        egomotion[:, 0] = 0.5
        valid = torch.ones(n_frames, dtype=torch.bool)
        if self.invalid_past_every and idx % self.invalid_past_every == 0:
            valid[0] = False
        frames = []
        for f in range(t_frames):
            boxes, labels = self.boxes(idx, f)
            frames.append({"boxes": boxes, "labels": labels,
                           "instance_tokens": [f"{idx}-{i}" for i in range(len(labels))],
                           "visibility": np.full(len(labels), 4)})
        sample = {
            "imgs": torch.randn(s, n, 3, h, w, generator=g),
            "rots": rots.clone(),
            "trans": torch.tensor([1.0, 0.0, 1.5]).expand(s, n, 3).clone(),
            "intrins": k.expand(s, n, 3, 3).clone(),
            "post_rots": torch.eye(3).expand(s, n, 3, 3).clone(),
            "post_trans": torch.zeros(s, n, 3),
            "future_egomotions": egomotion,
            "img_is_valid": valid,
            "has_invalid_frame": bool((~valid).any()),
            "aug_transform": torch.eye(4),
            "gt_boxes": torch.from_numpy(frames[0]["boxes"]).float(),
            "gt_labels": torch.from_numpy(frames[0]["labels"]).long(),
            "semantic_indices": torch.randint(0, 4, cfg.head.map.grid.shape, generator=g),
            "meta": {"sample_token": f"fake-{idx}", "lidar2ego_rotation": np.eye(3),
                     "lidar2ego_translation": np.array([0.9, 0.0, 1.8]), "ego2global": np.eye(4)},
        }
        if cfg.head.motion is not None:
            sample.update(motion_labels(frames if cfg.n_future > 0 else frames[:1], egomotion, None,
                                        cfg.head.motion.grid))
        return sample


def fake_collate(samples: list[dict]) -> dict:
    """The dataset's own collate (stacked tensors; boxes, labels and meta as per-sample lists)."""
    return collate(samples)
