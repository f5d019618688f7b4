"""Synthetic model inputs with a nuScenes-like camera rig, for tests and benchmarks (no data on disk needed)."""
from __future__ import annotations

import math

import torch

from beverse.config import CAMERA_NAMES, BEVerseConfig

# yaw of each camera (rad, ego frame, CCW from +x) in CAMERA_NAMES order, roughly nuScenes'
RIG_YAWS: tuple[float, ...] = (math.radians(55), 0.0, math.radians(-55), math.radians(110), math.pi, math.radians(-110))


def nuscenes_like_rig(image_size: tuple[int, int], stored_size: tuple[int, int] = (396, 704)) -> dict[str, torch.Tensor]:
    """Calibration of 6 cameras ``[N, ...]`` and the test-time image transform from ``stored_size`` (H, W).

    Intrinsics: nuScenes' 1266 px focal length scaled to the stored width; cameras 1.5 m above ground.
    post_rot / post_trans: resize by ``max(fH/h, fW/w) + 0.04`` then a bottom / centre crop (docs/PAPER_TO_CODE.md §7.3).
    """
    fh, fw = image_size
    h, w = stored_size
    f = 1266.0 * w / 1600.0
    k = torch.tensor([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])
    cam_to_ego_axes = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # optical z -> ego x
    rots, trans = [], []
    for yaw in RIG_YAWS:
        rz = torch.tensor([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        rots.append(rz @ cam_to_ego_axes)
        trans.append(torch.tensor([1.0 * math.cos(yaw), 0.5 * math.sin(yaw), 1.5]))
    r = max(fh / h, fw / w) + 0.04
    new_w, new_h = int(w * r), int(h * r)
    crop_h, crop_w = new_h - fh, int((new_w - fw) / 2)
    post_rot = torch.diag(torch.tensor([r, r, 1.0]))
    post_tran = torch.tensor([-float(crop_w), -float(crop_h), 0.0])
    n = len(CAMERA_NAMES)
    return {"rots": torch.stack(rots), "trans": torch.stack(trans), "intrins": k.expand(n, 3, 3).clone(),
            "post_rots": post_rot.expand(n, 3, 3).clone(), "post_trans": post_tran.expand(n, 3).clone()}


def random_batch(cfg: BEVerseConfig, batch_size: int = 1, seed: int = 0, image_size: tuple[int, int] | None = None,
                 device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """A model input batch with random images, the rig above for every frame and a small forward ego motion."""
    g = torch.Generator().manual_seed(seed)
    s, n = cfg.receptive_field, len(CAMERA_NAMES)
    fh, fw = image_size or cfg.image_encoder.image_size
    rig = nuscenes_like_rig((fh, fw))
    batch = {k: v.expand(batch_size, s, *v.shape).clone() for k, v in rig.items()}
    batch["imgs"] = torch.randn(batch_size, s, n, 3, fh, fw, generator=g)
    frames = s + cfg.n_future
    ego = torch.zeros(batch_size, frames, 6)
    ego[..., 0] = 2.5  # 5 m/s forward at 2 Hz
    ego[..., 5] = 0.02
    batch["future_egomotions"] = ego
    batch["img_is_valid"] = torch.ones(batch_size, frames, dtype=torch.bool)
    batch["aug_transform"] = torch.eye(4).expand(batch_size, 4, 4).clone()
    return {k: v.to(device) for k, v in batch.items()}
