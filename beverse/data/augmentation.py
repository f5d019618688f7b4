"""Image-view and BEV augmentation (docs/PAPER_TO_CODE.md §7.3, §7.4) and the box/point transforms they rely on.

Image view. An :class:`ImageAug` is resize -> crop -> horizontal flip -> rotation (PIL, in that order). Its 2D
transform maps a pixel of the *stored* image to the augmented network-input pixel, ``p' = P p + b`` (continuous
pixel coordinates, pixel i covering [i, i+1)); ``post_rot`` = P embedded in a 3x3 (1 at [2, 2]), ``post_tran`` =
(b, 0). Resize factors apply to the **stored** image (its actual size, not 1600 x 900):

* test: ``r = max(fH / h_img, fW / w_img) + 0.04``; crop_h = newH - fH (the bottom is kept), crop_w =
  int((newW - fW) / 2). For a 1600 x 900 image and the Tiny input (256, 704) this is the official (768, 432) image,
  crop (32, 176, 736, 432), post_rot 0.48 I, post_tran (-32, -176).
* train: ``r ~ U(resize_lim)``, crop_h = max(0, newH - fH), crop_w = int(U(0, max(0, newW - fW))), flip p = 0.5,
  rotation ~ U(-5.4, 5.4) degrees (counter-clockwise on screen). The crop may exceed the image (black padding)
  [docs/QUIRKS.md #25]. ``resize_lim`` is a factor on the stored image: the Tiny/Small presets' ranges are the official ones
  for 1600 x 900 images; presets made for smaller stored images (``nano``: 704 x 396) carry their own range.

BEV. A :class:`BevAug` is rotation theta -> scale s -> translation (zero) -> flips (docs/PAPER_TO_CODE.md §7.4). In row-vector form
points become ``p Q`` with Q = [[cos, -sin, 0], [sin, cos, 0], [0, 0, 1]] (i.e. they rotate by -theta), then times
s, then y -> -y (horizontal flip) and/or x -> -x (vertical flip). ``bev_aug_matrix`` gives the 4x4
``A = Flip @ [[s Q^T, t], [0, 1]]`` acting on column vectors; camera extrinsics become ``A @ [rot | tran]``.

Boxes are 9-vectors (x, y, z_bottom, x_size, y_size, z_size, yaw, vx, vy) with the clockwise-yaw convention of
docs/PAPER_TO_CODE.md §2 (the x_size edge points along (cos yaw, -sin yaw)).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image

__all__ = [
    "TEST_RESIZE_OFFSET",
    "IMAGE_ROTATION_LIM_DEG",
    "BEV_ROTATION_LIM",
    "BEV_SCALE_LIM",
    "ImageAug",
    "sample_image_aug",
    "eval_image_aug",
    "image_aug_matrices",
    "apply_image_aug",
    "BevAug",
    "sample_bev_aug",
    "bev_aug_matrix",
    "augment_boxes",
    "augment_points",
    "augment_extrinsics",
    "rotate_boxes",
    "wrap_yaw",
    "box_bottom_corners",
]

TEST_RESIZE_OFFSET = 0.04
IMAGE_ROTATION_LIM_DEG = (-5.4, 5.4)
IMAGE_FLIP_PROB = 0.5
BEV_ROTATION_LIM = (-0.3925, 0.3925)
BEV_SCALE_LIM = (0.95, 1.05)
BEV_FLIP_PROB = 0.5


# ----------------------------------------------------------------------------------------------------------------
# Image view
# ----------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ImageAug:
    """One image-view augmentation.

    ``resize`` factor on the stored image; ``resize_dims`` = (newW, newH) = (int(w r), int(h r));
    ``crop`` = (x0, y0, x1, y1) in resized pixels (x1 - x0 = fW, y1 - y0 = fH); ``rotate_deg`` counter-clockwise.
    """

    resize: float
    resize_dims: tuple[int, int]
    crop: tuple[int, int, int, int]
    flip: bool = False
    rotate_deg: float = 0.0


def eval_image_aug(image_size: tuple[int, int], final_size: tuple[int, int]) -> ImageAug:
    """Deterministic test-time transform. ``image_size`` = (w, h) of the stored image, ``final_size`` = (fH, fW)."""
    w, h = image_size
    fh, fw = final_size
    r = max(fh / h, fw / w) + TEST_RESIZE_OFFSET
    new_w, new_h = int(w * r), int(h * r)
    crop_h = new_h - fh
    crop_w = int((new_w - fw) / 2)
    return ImageAug(r, (new_w, new_h), (crop_w, crop_h, crop_w + fw, crop_h + fh))


def sample_image_aug(image_size: tuple[int, int], final_size: tuple[int, int], resize_lim: tuple[float, float],
                     rng: np.random.Generator | None, train: bool) -> ImageAug:
    """Training draw (``train``) or the test transform. ``image_size`` = (w, h), ``final_size`` = (fH, fW)."""
    if not train:
        return eval_image_aug(image_size, final_size)
    if rng is None:
        raise ValueError("training augmentation needs an rng")
    w, h = image_size
    fh, fw = final_size
    r = float(rng.uniform(*resize_lim))
    new_w, new_h = int(w * r), int(h * r)
    crop_h = max(0, new_h - fh)
    crop_w = int(rng.uniform(0, max(0, new_w - fw)))
    flip = bool(rng.uniform() < IMAGE_FLIP_PROB)
    rot = float(rng.uniform(*IMAGE_ROTATION_LIM_DEG))
    return ImageAug(r, (new_w, new_h), (crop_w, crop_h, crop_w + fw, crop_h + fh), flip, rot)


def image_aug_matrices(aug: ImageAug) -> tuple[torch.Tensor, torch.Tensor]:
    """(post_rot [3, 3], post_tran [3]) float32 of ``p' = P p + b`` (stored-image pixel -> augmented pixel)."""
    p = aug.resize * np.eye(2)
    b = -np.array([aug.crop[0], aug.crop[1]], dtype=np.float64)
    fw, fh = aug.crop[2] - aug.crop[0], aug.crop[3] - aug.crop[1]
    if aug.flip:
        f = np.diag([-1.0, 1.0])
        p = f @ p
        b = f @ b + np.array([fw, 0.0])
    t = math.radians(aug.rotate_deg)
    g = np.array([[math.cos(t), math.sin(t)], [-math.sin(t), math.cos(t)]])
    c = np.array([fw / 2.0, fh / 2.0])
    p = g @ p
    b = g @ b + c - g @ c
    post_rot = torch.eye(3)
    post_rot[:2, :2] = torch.as_tensor(p, dtype=torch.float32)
    post_tran = torch.zeros(3)
    post_tran[:2] = torch.as_tensor(b, dtype=torch.float32)
    return post_rot, post_tran


def apply_image_aug(img: Image.Image, aug: ImageAug) -> Image.Image:
    """Resize (bicubic) -> crop (black padding outside) -> flip -> rotate (nearest, same size) with PIL."""
    out = img.resize(aug.resize_dims, resample=Image.Resampling.BICUBIC)
    out = out.crop(aug.crop)
    if aug.flip:
        out = out.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
    if aug.rotate_deg != 0.0:
        out = out.rotate(aug.rotate_deg, resample=Image.Resampling.NEAREST)
    return out


# ----------------------------------------------------------------------------------------------------------------
# BEV
# ----------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BevAug:
    """BEV augmentation parameters: rotation (rad), scale, translation (m), flips (horizontal: y -> -y,
    vertical: x -> -x)."""

    rotation: float = 0.0
    scale: float = 1.0
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    flip_horizontal: bool = False
    flip_vertical: bool = False

    @property
    def is_identity(self) -> bool:
        return self == BevAug()


def sample_bev_aug(rng: np.random.Generator) -> BevAug:
    """Training draw: theta ~ U(+-0.3925), s ~ U(0.95, 1.05), zero translation, independent flips p = 0.5."""
    rot = float(rng.uniform(*BEV_ROTATION_LIM))
    scale = float(rng.uniform(*BEV_SCALE_LIM))
    fh = bool(rng.uniform() < BEV_FLIP_PROB)
    fv = bool(rng.uniform() < BEV_FLIP_PROB)
    return BevAug(rot, scale, (0.0, 0.0, 0.0), fh, fv)


def _rowvec_rotation(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _flip_signs(aug: BevAug) -> np.ndarray:
    return np.array([-1.0 if aug.flip_vertical else 1.0, -1.0 if aug.flip_horizontal else 1.0, 1.0])


def bev_aug_matrix(aug: BevAug) -> np.ndarray:
    """The 4x4 ``A`` (float64, column vectors) mapping un-augmented ego coordinates to augmented ones."""
    a = np.eye(4)
    a[:3, :3] = aug.scale * _rowvec_rotation(aug.rotation).T
    a[:3, 3] = np.asarray(aug.translation, dtype=np.float64)
    return np.diag(np.concatenate([_flip_signs(aug), [1.0]])) @ a


def wrap_yaw(yaw: np.ndarray) -> np.ndarray:
    """Wrap angles into [-pi, pi) (mmdet3d ``limit_period(yaw, 0.5, 2 pi)``)."""
    return yaw - np.floor(yaw / (2 * np.pi) + 0.5) * 2 * np.pi


def rotate_boxes(boxes: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Rotate [n, 9] boxes by a row-vector matrix ``rot`` [3, 3] (p' = p rot), mmdet3d semantics:
    centres p rot, velocity v rot[:2, :2], yaw += atan2(rot[1, 0], rot[0, 0])."""
    out = boxes.astype(np.float64, copy=True)
    out[:, :3] = out[:, :3] @ rot
    out[:, 6] += math.atan2(rot[1, 0], rot[0, 0])
    out[:, 7:9] = out[:, 7:9] @ rot[:2, :2]
    return out


def augment_boxes(boxes: np.ndarray, aug: BevAug) -> np.ndarray:
    """Apply a BEV augmentation to [n, 9] ego-frame boxes (docs/PAPER_TO_CODE.md §7.4 order: rotate, scale, translate, flip)."""
    out = rotate_boxes(boxes, _rowvec_rotation(aug.rotation))
    out[:, :6] *= aug.scale
    out[:, 7:9] *= aug.scale
    out[:, :3] += np.asarray(aug.translation)
    if aug.flip_horizontal:
        out[:, 1] *= -1
        out[:, 8] *= -1
        out[:, 6] = np.pi - out[:, 6]
    if aug.flip_vertical:
        out[:, 0] *= -1
        out[:, 7] *= -1
        out[:, 6] = -out[:, 6]
    return out


def augment_points(points: np.ndarray, aug: BevAug) -> np.ndarray:
    """Apply a BEV augmentation to points [n, 3] (ego frame, metres); same as ``A`` on column vectors."""
    a = bev_aug_matrix(aug)
    return points @ a[:3, :3].T + a[:3, 3]


def augment_extrinsics(rots: torch.Tensor, trans: torch.Tensor, aug_matrix: torch.Tensor | np.ndarray
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera -> ego extrinsics ``rots`` [..., 3, 3], ``trans`` [..., 3] -> camera -> augmented ego."""
    a = torch.as_tensor(aug_matrix, dtype=rots.dtype)
    r = a[:3, :3]
    return r @ rots, trans @ r.T + a[:3, 3]


def box_bottom_corners(boxes: np.ndarray) -> np.ndarray:
    """Bottom-face corners [n, 4, 2] (x, y) of boxes [n, >=7], in the cyclic order x0y0, x0y1, x1y1, x1y0
    (x0/x1 = -/+ x_size/2 before rotation), rotated clockwise by yaw (docs/PAPER_TO_CODE.md §2)."""
    dx, dy, yaw = boxes[:, 3], boxes[:, 4], boxes[:, 6]
    unit = np.array([[-0.5, -0.5], [-0.5, 0.5], [0.5, 0.5], [0.5, -0.5]])
    off = unit[None] * np.stack([dx, dy], -1)[:, None]  # [n, 4, 2]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    # row vector times [[c, -s], [s, c]]
    x = off[..., 0] * c + off[..., 1] * s
    y = -off[..., 0] * s + off[..., 1] * c
    return np.stack([x, y], -1) + boxes[:, None, :2]
