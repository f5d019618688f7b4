"""BEVerse dataset: nuScenes keyframes -> model inputs and labels (docs/PAPER_TO_CODE.md §7.2-§7.6).

One item per keyframe. With S = ``config.receptive_field`` input frames and ``n_future`` future frames the window is
F = S + n_future keyframes (past ..., present, future ...) of the same scene; frames outside the scene are invalid
(``img_is_valid`` False, identity ego motion, their images replaced by the present frame's cameras, their labels
ignore). Samples are ordered by (scene_token, timestamp) as in the official dataset.

Item (``BEVerseDataset[i]``; ``collate`` adds the batch dimension B in front and keeps lists for boxes and meta):

* ``imgs`` [S, N, 3, fH, fW] float32 ImageNet-normalised; N = 6 cameras in ``CAMERA_NAMES`` order;
* ``rots`` [S, N, 3, 3], ``trans`` [S, N, 3]: camera -> that frame's (augmented) ego =
  A @ lidar2ego(present) @ sensor2lidar(frame);
* ``intrins`` [S, N, 3, 3] of the stored image; ``post_rots`` [S, N, 3, 3], ``post_trans`` [S, N, 3];
* ``future_egomotions`` [F, 6] (pose vectors of M_k = inv(E_{k+1}) E_k, zeros = identity), ``img_is_valid`` [F]
  bool, ``has_invalid_frame`` bool, ``aug_transform`` [4, 4] (identity at test);
* ``gt_boxes`` [n, 9] (x, y, z_bottom, x_size, y_size, z_size, yaw, vx, vy) present ego frame, clockwise yaw,
  ``gt_labels`` [n] long: valid boxes (lidar + radar points > 0) of the 10 classes with the centre strictly inside
  the detection grid;
* ``semantic_indices`` [Hm, Wm] long on the map grid;
* raw motion labels ``motion_segmentation`` [T, H, W], ``motion_instance`` [T, H, W], ``instance_centerness``
  [T, 1, H, W], ``instance_offset`` / ``instance_flow`` [T, 2, H, W] on the motion grid, T = 1 + n_future (use
  :func:`beverse.data.labels.align_motion_labels` to bring them into the present frame);
* ``meta``: tokens, scene name, timestamp, lidar2ego, ego2global, image/depth paths per frame and camera, location.
"""
from __future__ import annotations

import os
import threading
import warnings
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

from beverse.batch import collate  # the batch contract's collate, re-exported for the data loaders
from beverse.config import CAMERA_NAMES, CLASS_NAMES, DET_GRID, MAP_GRID, MOTION_GRID, BEVerseConfig, BEVGrid
from beverse.data.augmentation import (BevAug, apply_image_aug, augment_boxes, augment_extrinsics, augment_points,
                                       bev_aug_matrix, image_aug_matrices, rotate_boxes, sample_bev_aug,
                                       sample_image_aug, wrap_yaw)
from beverse.data.depth import cell_depth_targets, depth_to_network_input, read_depth_png
from beverse.data.labels import motion_labels, rasterize_map
from beverse.data.map_vectors import MapStore, MapVector, extract_map_vectors
from beverse.data.index import open_tables
from beverse.data.nuscenes import DataError, SampleInfo, build_sample_info
from beverse.geometry import mat_to_pose_vec

__all__ = ["BEVerseDataset", "collate", "IMAGENET_MEAN", "IMAGENET_STD", "load_image"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
EMPTY_GT_RETRIES = 20
INFO_CACHE = 256
"""Sample infos kept per process by default (a bounded LRU: a loader worker's memory does not grow over an epoch)."""
TRAIN_INFO_CACHE = 4096
"""The training set's: each item reads ~8 infos (its frames and their successors) at ~27 ms per build, in random
order; 4096 holds a 24 x 40-keyframe set whole (~10-20 KB each pickled, ~60 MB at most per worker)."""
IMAGE_CACHE = 48
"""Decoded network-input images kept per process in evaluation mode (LRU; two samples' 3-frame windows of 6
cameras are 36): the next keyframe of a scene re-uses its past frames' images instead of decoding all 18 again."""
DECODE_THREADS = 2
"""Threads decoding an evaluation-mode item's new images at once (PIL releases the GIL while it decodes and
resizes; the studio's next keyframe decodes its 6 new images on both cores)."""
_decode_pool: tuple[int, ThreadPoolExecutor] | None = None
_decode_pool_lock = threading.Lock()
_MEAN_255 = torch.tensor(IMAGENET_MEAN) * 255.0
_INV_STD_255 = 1.0 / (torch.tensor(IMAGENET_STD) * 255.0)


def load_image(path: Path) -> Image.Image:
    """RGB PIL image; DataError naming the file if it is missing or unreadable."""
    if not path.is_file():
        raise DataError(f"missing image file: {path}")
    try:
        with Image.open(path) as im:
            im.load()  # decoded now: the image outlives the file (no copy when it is RGB already)
            return im if im.mode == "RGB" else im.convert("RGB")
    except (UnidentifiedImageError, OSError) as exc:
        raise DataError(f"corrupt image file {path}: {exc}") from exc


def _to_tensor(img: Image.Image) -> torch.Tensor:
    """RGB image -> [3, H, W] float32, (x / 255 - mean) / std."""
    arr = torch.from_numpy(np.array(img, dtype=np.float32))  # [H, W, 3], own copy
    arr.sub_(_MEAN_255).mul_(_INV_STD_255)
    return arr.permute(2, 0, 1).contiguous()


def _decoder_pool() -> ThreadPoolExecutor:
    """This process's decode threads (made on first use; a forked loader worker makes its own)."""
    global _decode_pool
    with _decode_pool_lock:
        if _decode_pool is None or _decode_pool[0] != os.getpid():
            _decode_pool = (os.getpid(), ThreadPoolExecutor(DECODE_THREADS, thread_name_prefix="beverse-decode"))
        return _decode_pool[1]


class BEVerseDataset(torch.utils.data.Dataset):
    """nuScenes (or the synthetic nuScenes-schema world) as BEVerse samples.

    Args:
        dataroot: dataset root; version: table directory (``v1.0-mini``, ...).
        config: the model config (input frames, future frames, image size, task grids, train resize range).
        split: split name (mini splits or ``splits.json``), None = all scenes.
        train: training augmentation (image-view + BEV) instead of the deterministic test transform.
        seed: seed of the augmentation RNG (per process); None = OS entropy.
        train_resize_lim: override of ``config.train_resize_lim`` (factor on the stored image).
        filter_empty_gt: in training, replace items without detection boxes (mmdet3d ``filter_empty_gt``).
        eval_bev_aug: the BEV augmentation of evaluation items (identity by default): a fixed mirror lets a probe
            ask what the model predicts in a mirrored world (inputs, labels and ``aug_transform`` all mirrored).
        index: read the tables through the memory-mapped index (:mod:`beverse.data.index`, built on first use);
            False = the plain in-memory reader; None = the index unless ``$BEVERSE_NO_INDEX=1``.
        index_dir: parent folder of the index (default: beside the tables, else the user cache;
            ``$BEVERSE_INDEX_DIR`` overrides).
        info_cache: sample infos kept per process (LRU).
    """

    def __init__(self, dataroot: str | Path, version: str, config: BEVerseConfig, split: str | None = None,
                 train: bool = False, *, seed: int | None = None,
                 train_resize_lim: tuple[float, float] | None = None, filter_empty_gt: bool = True,
                 depth_targets: bool = False, eval_bev_aug: BevAug = BevAug(), index: bool | None = None,
                 index_dir: str | Path | None = None, info_cache: int = INFO_CACHE) -> None:
        self.dataroot = Path(dataroot)
        self.version = version
        self.config = config
        self.train = train
        self.filter_empty_gt = filter_empty_gt
        self.depth_targets = depth_targets
        self.eval_bev_aug = eval_bev_aug
        self.tables = open_tables(self.dataroot, version, index=index, index_dir=index_dir)
        self.maps = MapStore(self.dataroot)
        self.camera_names: tuple[str, ...] = CAMERA_NAMES
        self.class_names: tuple[str, ...] = CLASS_NAMES
        self.n_past = config.receptive_field - 1
        self.n_future = config.n_future
        self.image_size: tuple[int, int] = config.image_encoder.image_size
        self.resize_lim = tuple(train_resize_lim or config.train_resize_lim)
        self.det_grid: BEVGrid = config.head.det.grid if config.head.det is not None else DET_GRID
        self.map_grid: BEVGrid = config.head.map.grid if config.head.map is not None else MAP_GRID
        self.motion_grid: BEVGrid = config.head.motion.grid if config.head.motion is not None else MOTION_GRID
        self._seed = seed
        self._rng_pid: int | None = None
        self._rng: np.random.Generator | None = None
        self._infos: OrderedDict[str, SampleInfo] = OrderedDict()  # LRU, info_cache entries per process
        self._info_cache = info_cache
        # evaluation only (its augmentation is a function of the image size): (path, mtime, size) -> (tensor, aug)
        self._decoded: OrderedDict[tuple[str, int, int], tuple[torch.Tensor, Any]] = OrderedDict()
        self._warned_resize = False

        scene_tokens = self.tables.scenes_of_split(split)
        entries: list[tuple[str, int, str]] = []
        self._scenes: list[tuple[str, str, list[str]]] = []
        for st in scene_tokens:
            tokens = self.tables.scene_sample_tokens(st)
            name = self.tables.get("scene", st)["name"]
            ordered = sorted(tokens, key=lambda t: self.tables.get("sample", t)["timestamp"])
            self._scenes.append((st, name, ordered))
            entries.extend((st, self.tables.get("sample", t)["timestamp"], t) for t in tokens)
        entries.sort(key=lambda e: (e[0], e[1]))
        self._scenes.sort(key=lambda s: s[0])
        self._tokens: list[str] = [e[2] for e in entries]
        self._scene_of: list[str] = [e[0] for e in entries]
        self._index: dict[str, int] = {t: i for i, t in enumerate(self._tokens)}

    # -- indexing ----------------------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._tokens)

    @property
    def sample_tokens(self) -> list[str]:
        return list(self._tokens)

    @property
    def scenes(self) -> list[tuple[str, str, list[str]]]:
        """(scene_token, scene name, sample tokens in time order), in dataset order."""
        return [(t, n, list(s)) for t, n, s in self._scenes]

    def index_of(self, sample_token: str) -> int:
        try:
            return self._index[sample_token]
        except KeyError:
            raise KeyError(f"sample {sample_token!r} is not in this dataset/split") from None

    def load_sample(self, sample_token: str) -> dict[str, Any]:
        return self[self.index_of(sample_token)]

    def info(self, index: int) -> SampleInfo:
        token = self._tokens[index]
        info = self._infos.get(token)
        if info is None:
            info = self._infos[token] = build_sample_info(self.tables, token, self.camera_names, self.class_names)
            if len(self._infos) > self._info_cache:
                self._infos.popitem(last=False)
        else:
            self._infos.move_to_end(token)
        return info

    def window(self, index: int) -> list[int]:
        """F dataset indices (past .., present, future ..); -1 where outside the list or in another scene."""
        scene = self._scene_of[index]
        out = []
        for k in range(index - self.n_past, index + self.n_future + 1):
            ok = 0 <= k < len(self._tokens) and self._scene_of[k] == scene
            out.append(k if ok else -1)
        return out

    def _generator(self) -> np.random.Generator:
        """Augmentation RNG of this process (a DataLoader worker gets its own stream: seed, worker id)."""
        pid = os.getpid()
        if self._rng is None or self._rng_pid != pid:
            worker = torch.utils.data.get_worker_info()
            if self._seed is None:
                seed: int | list[int] | None = None
            else:
                seed = self._seed if worker is None else [self._seed, worker.id]
            self._rng = np.random.default_rng(seed)
            self._rng_pid = pid
        return self._rng

    # -- pieces ------------------------------------------------------------------------------------------------

    def _egomotions(self, window: list[int]) -> torch.Tensor:
        out = torch.zeros(len(window), 6, dtype=torch.float32)
        for j, k in enumerate(window):
            if k < 0 or k + 1 >= len(self._tokens) or self._scene_of[k + 1] != self._scene_of[k]:
                continue
            e_k, e_next = self.info(k).ego2global, self.info(k + 1).ego2global
            m = np.linalg.inv(e_next) @ e_k
            out[j] = mat_to_pose_vec(torch.from_numpy(m)).to(torch.float32)
        return out

    def _label_frame(self, k: int, bev: BevAug) -> dict[str, Any] | None:
        if k < 0:
            return None
        info = self.info(k)
        boxes = np.zeros((len(info.gt_boxes), 9))
        boxes[:, :7] = info.gt_boxes
        boxes[:, 2] -= boxes[:, 5] / 2.0  # centre -> bottom centre
        boxes[:, 7:9] = np.nan_to_num(info.gt_velocity, nan=0.0)
        boxes = rotate_boxes(boxes, info.lidar2ego_rotation.T)  # LiDAR -> ego of that frame
        boxes[:, :3] += info.lidar2ego_translation
        boxes = augment_boxes(boxes, bev)
        return {"boxes": boxes, "labels": info.gt_labels, "instance_tokens": info.instance_tokens,
                "visibility": info.visibility, "valid": info.valid_flag}

    def _map_vectors(self, info: SampleInfo, bev: BevAug) -> list[MapVector]:
        m = self.maps.get(info.location)
        yaw = quaternion_yaw_from_matrix(info.ego2global)
        patch = (self.det_grid.ybound[1] - self.det_grid.ybound[0], self.det_grid.xbound[1] - self.det_grid.xbound[0])
        vectors = extract_map_vectors(m, info.ego2global[:3, 3], yaw, patch)
        return [MapVector(augment_points(v.points, bev) if len(v.points) else v.points, v.label) for v in vectors]

    def _images(self, window: list[int], present: SampleInfo, bev_matrix: np.ndarray
                ) -> tuple[dict[str, torch.Tensor], list[dict[str, str]], list[dict[str, str | None]]]:
        s, n = self.n_past + 1, len(self.camera_names)
        fh, fw = self.image_size
        imgs = torch.zeros(s, n, 3, fh, fw)
        rots, trans = torch.zeros(s, n, 3, 3), torch.zeros(s, n, 3)
        intrins, post_rots, post_trans = torch.zeros(s, n, 3, 3), torch.zeros(s, n, 3, 3), torch.zeros(s, n, 3)
        paths: list[dict[str, str]] = []
        depth_paths: list[dict[str, str | None]] = []
        l2e_r, l2e_t = present.lidar2ego_rotation, present.lidar2ego_translation
        rng = self._generator() if self.train else None
        augs: dict[str, Any] = {}
        done: dict[Path, torch.Tensor] = {}
        hits, decoding = self._start_decoding(window[:s], present)
        for si, k in enumerate(window[:s]):
            info = self.info(k) if k >= 0 else present
            paths.append({})
            depth_paths.append({})
            for ci, cam in enumerate(self.camera_names):
                ci_info = info.cams[cam]
                if ci_info.data_path in done:  # a substituted past frame: same image, same augmentation
                    imgs[si, ci] = done[ci_info.data_path]
                elif (hit := hits.get(ci_info.data_path)) is not None:
                    augs.setdefault(cam, hit[1])
                    imgs[si, ci] = done[ci_info.data_path] = hit[0]
                else:
                    pending = decoding.get(ci_info.data_path)
                    img, aug, tensor = pending.result() if pending is not None else \
                        (load_image(ci_info.data_path), None, None)
                    if cam not in augs:  # one augmentation per camera, shared by all frames
                        self._check_resize(img.size)
                        augs[cam] = aug if aug is not None else \
                            sample_image_aug(img.size, (fh, fw), self.resize_lim, rng, self.train)
                    if tensor is None or aug != augs[cam]:
                        tensor = _to_tensor(apply_image_aug(img, augs[cam]))
                    imgs[si, ci] = done[ci_info.data_path] = tensor
                    self._keep_decoded(ci_info.data_path, done[ci_info.data_path], augs[cam])
                post_rots[si, ci], post_trans[si, ci] = image_aug_matrices(augs[cam])
                intrins[si, ci] = torch.from_numpy(ci_info.intrinsic).to(torch.float32)
                r = l2e_r @ ci_info.sensor2lidar_rotation
                t = l2e_r @ ci_info.sensor2lidar_translation + l2e_t
                rots[si, ci] = torch.from_numpy(r).to(torch.float32)
                trans[si, ci] = torch.from_numpy(t).to(torch.float32)
                paths[si][cam] = str(ci_info.data_path)
                depth_paths[si][cam] = None if ci_info.depth_path is None else str(ci_info.depth_path)
        rots, trans = augment_extrinsics(rots, trans, torch.from_numpy(bev_matrix).to(torch.float32))
        return ({"imgs": imgs, "rots": rots, "trans": trans, "intrins": intrins, "post_rots": post_rots,
                 "post_trans": post_trans}, paths, depth_paths)

    def _start_decoding(self, window: list[int], present: SampleInfo
                        ) -> tuple[dict[Path, tuple[torch.Tensor, Any]], dict[Path, Future]]:
        """Evaluation mode: the cached images of the input frames ``window`` and, for the others, their decode
        (image, its evaluation augmentation, network-input tensor) started on the decode threads. The caller
        uses them in its own order, so the item (and which error is raised first) is the sequential one's. Training
        decodes in the caller (its augmentation draws come in order)."""
        hits: dict[Path, tuple[torch.Tensor, Any]] = {}
        todo: list[Path] = []
        if self.train:
            return hits, {}
        for k in window:
            info = self.info(k) if k >= 0 else present
            for cam in self.camera_names:
                path = info.cams[cam].data_path
                if path in hits or path in todo:
                    continue
                hit = self._decoded_image(path)
                if hit is not None:
                    hits[path] = hit
                else:
                    todo.append(path)
        if len(todo) < 2:
            return hits, {}
        fh, fw = self.image_size

        def decode(path: Path) -> tuple[Image.Image, Any, torch.Tensor]:
            img = load_image(path)
            aug = sample_image_aug(img.size, (fh, fw), self.resize_lim, None, False)
            return img, aug, _to_tensor(apply_image_aug(img, aug))
        pool = _decoder_pool()
        return hits, {path: pool.submit(decode, path) for path in todo}

    @staticmethod
    def _image_key(path: Path) -> tuple[str, int, int] | None:
        try:
            st = os.stat(path)
        except OSError:
            return None  # missing: load_image raises the DataError naming it
        return str(path), st.st_mtime_ns, st.st_size

    def _decoded_image(self, path: Path) -> tuple[torch.Tensor, Any] | None:
        """The cached network-input tensor and augmentation of ``path`` (evaluation mode, file unchanged)."""
        if self.train:
            return None
        key = self._image_key(path)
        hit = None if key is None else self._decoded.get(key)
        if hit is not None:
            self._decoded.move_to_end(key)
        return hit

    def _keep_decoded(self, path: Path, tensor: torch.Tensor, aug: Any) -> None:
        if self.train:
            return
        key = self._image_key(path)
        if key is not None:
            self._decoded[key] = (tensor, aug)
            if len(self._decoded) > IMAGE_CACHE:
                self._decoded.popitem(last=False)

    def _depth_targets(self, paths: dict[str, str | None], post_rots: torch.Tensor, post_trans: torch.Tensor
                       ) -> torch.Tensor:
        """``[N, fH, fW]`` present-frame depth (metres) at the pixels of the frustum rays, 0 where the dataroot has
        no depth image or the pixel no depth."""
        ds = self.config.view_transformer.downsample
        fh, fw = self.image_size[0] // ds, self.image_size[1] // ds
        out = torch.zeros(len(self.camera_names), fh, fw)
        for ci, cam in enumerate(self.camera_names):
            raw = read_depth_png(paths.get(cam))
            if raw is not None:
                net = depth_to_network_input(raw, post_rots[ci].numpy(), post_trans[ci].numpy(), self.image_size)
                out[ci] = torch.from_numpy(cell_depth_targets(net, ds))
        return out

    def _check_resize(self, size: tuple[int, int]) -> None:
        if self.train and not self._warned_resize and int(size[0] * self.resize_lim[1]) < self.image_size[1]:
            warnings.warn(f"train_resize_lim {self.resize_lim} on {size[0]}x{size[1]} images never fills the "
                          f"{self.image_size[1]}-px input width (the range is a factor on the stored image; pass "
                          f"train_resize_lim for this image size)", stacklevel=3)
            self._warned_resize = True

    def _det_targets(self, frame: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        boxes, labels = frame["boxes"], np.asarray(frame["labels"])
        g = self.det_grid
        keep = (frame["valid"] & (labels >= 0) & (boxes[:, 0] > g.xbound[0]) & (boxes[:, 0] < g.xbound[1])
                & (boxes[:, 1] > g.ybound[0]) & (boxes[:, 1] < g.ybound[1]))
        out = boxes[keep].copy()
        out[:, 6] = wrap_yaw(out[:, 6])
        return torch.from_numpy(out).to(torch.float32), torch.from_numpy(labels[keep].astype(np.int64))

    # -- item --------------------------------------------------------------------------------------------------

    def __getitem__(self, index: int) -> dict[str, Any]:
        """The item of ``index``. Training (``filter_empty_gt``): an item without any detection box is replaced by
        the item of another random index, as mmdet3d does (at most ``EMPTY_GT_RETRIES`` draws; then the empty
        item is returned)."""
        if not 0 <= index < len(self):
            raise IndexError(index)
        item = self._build(index)
        if self.train and self.filter_empty_gt:
            rng = self._generator()
            for _ in range(EMPTY_GT_RETRIES):
                if len(item["gt_labels"]):
                    break
                item = self._build(int(rng.integers(len(self))))
        return item

    def _build(self, index: int) -> dict[str, Any]:
        window = self.window(index)
        present = self.info(index)
        bev = sample_bev_aug(self._generator()) if self.train else self.eval_bev_aug
        a = bev_aug_matrix(bev)
        a_t = torch.from_numpy(a).to(torch.float32)

        item: dict[str, Any] = {}
        inputs, paths, depth_paths = self._images(window, present, a)
        item.update(inputs)
        egomotions = self._egomotions(window)
        item["future_egomotions"] = egomotions
        valid = torch.tensor([k >= 0 for k in window], dtype=torch.bool)
        item["img_is_valid"] = valid
        item["has_invalid_frame"] = bool((~valid).any())
        item["aug_transform"] = a_t
        if self.depth_targets:
            item["gt_depth"] = self._depth_targets(depth_paths[-1], inputs["post_rots"][-1], inputs["post_trans"][-1])

        frames = [self._label_frame(k, bev) for k in window[self.n_past:]]
        item["gt_boxes"], item["gt_labels"] = self._det_targets(frames[0])
        item["semantic_indices"] = torch.from_numpy(rasterize_map(self._map_vectors(present, bev), self.map_grid))
        item.update(motion_labels(frames, egomotions, None if bev.is_identity else a_t, self.motion_grid,
                                  self.class_names))
        scene_name = self.tables.get("scene", present.scene_token)["name"]
        item["meta"] = {
            "sample_token": present.token, "scene_token": present.scene_token, "scene_name": scene_name,
            "timestamp": present.timestamp, "lidar2ego_rotation": present.lidar2ego_rotation.copy(),
            "lidar2ego_translation": present.lidar2ego_translation.copy(), "ego2global": present.ego2global.copy(),
            "image_paths": paths, "depth_paths": depth_paths, "location": present.location,
            "frame_tokens": [self._tokens[k] if k >= 0 else None for k in window],
        }
        return item


def quaternion_yaw_from_matrix(pose: np.ndarray) -> float:
    """Devkit ``quaternion_yaw`` of a pose [4, 4]: heading of its rotated x axis, radians."""
    return float(np.arctan2(pose[1, 0], pose[0, 0]))


