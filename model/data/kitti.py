"""Torch dataset over a KITTI-layout folder (``geometry.kitti.dataset.KittiFolder``): real KITTI and the
synthetic scenes alike.

A sample (``__getitem__``) is a dict:

- ``left``, ``right``: (3, h, w) float32 RGB 0-255, resized per the preset's input policy (not padded)
- ``targets``: dict of tensors (keys of :mod:`model.structures`, network-input pixels); training only
- ``frame_id`` str, ``scale`` (sx, sy) network pixels per original pixel, ``image_size`` (W, H)
  of the original images, ``P2``/``P3`` (3, 4) float64 (after a flip, the flipped pair's),
  ``flipped`` bool.

:func:`collate` pads a batch to a common size (a multiple of ``pad_multiple``, zeros at the
bottom/right) and returns ``(left (N, 3, H, W), right, targets list, samples list)``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from geometry.kitti.dataset import DatasetError, KittiFolder, png_size
from model.config import StereoRCNNConfig
from model.data.flip import flip_sample
from model.structures import TARGET_KEYS
from model.targets import frame_targets, scale_targets


def resize_pair(left_rgb: np.ndarray, right_rgb: np.ndarray, cfg: StereoRCNNConfig, focal_px: float
                ) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    """Resize both (H, W, 3) uint8 images of a camera of focal length ``focal_px`` per the input
    policy -> (h, w, 3) images and (sx, sy)."""
    height, width = left_rgb.shape[:2]
    if right_rgb.shape != left_rgb.shape:
        raise DatasetError(f"left {left_rgb.shape} and right {right_rgb.shape} images differ in size")
    s = cfg.resize_factor(width, height, focal_px)
    new_w, new_h = max(1, int(round(width * s))), max(1, int(round(height * s)))
    if (new_w, new_h) == (width, height):
        return left_rgb, right_rgb, (1.0, 1.0)
    left = cv2.resize(left_rgb, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    right = cv2.resize(right_rgb, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    return left, right, (new_w / width, new_h / height)


def to_tensor(img_rgb: np.ndarray) -> Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float32 0-255."""
    return torch.from_numpy(np.ascontiguousarray(img_rgb.transpose(2, 0, 1))).float()


class StereoKittiDataset(torch.utils.data.Dataset):
    """Frames of one split of a KITTI-layout folder.

    Args:
        root: the folder (``training/image_2`` ...).
        split: ImageSets name, a list file, or ``None``/``"all"``.
        cfg: the preset (input policy, classes, flip, minimum box height).
        train: compute targets, drop frames without a usable object, flip when ``cfg.flip``.
        seed: flips are drawn from ``np.random.default_rng([seed, epoch, index])`` (see
            :meth:`set_epoch`): reproducible and independent of worker processes.
        cache: keep decoded images in memory (small datasets: PNG decoding is then paid once).
    """

    def __init__(self, root: str | Path, split: str | Path | None, cfg: StereoRCNNConfig, *, train: bool = True,
                 seed: int = 0, limit: int | None = None, cache: bool = False) -> None:
        self.folder = KittiFolder(root)
        self._cache: dict[str, tuple[np.ndarray, np.ndarray]] | None = {} if cache else None
        self.cfg = cfg
        self.train = train
        self.seed = seed
        self.epoch = 0
        ids = self.folder.split_ids(split)
        if limit is not None:
            ids = ids[:limit]
        if train:
            if not self.folder.has_labels():
                raise DatasetError(f"{root}: training needs training/label_2")
            ids = [f for f in ids if len(self._targets(f)["labels"]) > 0]
            if not ids:
                raise DatasetError(f"{root} split {split}: no frame with a usable {'/'.join(cfg.classes)}")
        self.frame_ids = ids

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.frame_ids)

    def _targets(self, frame_id: str, calib=None, size: tuple[int, int] | None = None) -> dict[str, np.ndarray]:
        """The frame's targets; ``calib`` and the image ``size`` (W, H) are read when not given."""
        return frame_targets(self.folder.labels(frame_id), calib if calib is not None else self.folder.calib(frame_id),
                             size if size is not None else png_size(self.folder.left_path(frame_id)),
                             classes=self.cfg.classes, min_height_px=self.cfg.min_box_height_px,
                             box_target=self.cfg.box_target)

    def raw_sample(self, index: int) -> dict:
        """The sample at original resolution with numpy images and targets (no flip, no resize)."""
        fid = self.frame_ids[index]
        calib = self.folder.calib(fid)
        if self._cache is not None and fid in self._cache:
            left, right = self._cache[fid]
        else:
            left, right = self.folder.read_left(fid), self.folder.read_right(fid)
            if self._cache is not None:
                self._cache[fid] = (left, right)
        sample = {"frame_id": fid, "left": left, "right": right, "P2": calib.P2, "P3": calib.P3, "flipped": False}
        if self.train:
            h, w = sample["left"].shape[:2]
            sample["targets"] = self._targets(fid, calib, (w, h))
        return sample

    def __getitem__(self, index: int) -> dict:
        sample = self.raw_sample(index)
        if self.train and self.cfg.flip:
            if np.random.default_rng([self.seed, self.epoch, index]).random() < 0.5:
                sample = flip_sample(sample)
        h, w = sample["left"].shape[:2]
        left, right, (sx, sy) = resize_pair(sample["left"], sample["right"], self.cfg, float(sample["P2"][0, 0]))
        out = {"frame_id": sample["frame_id"], "left": to_tensor(left), "right": to_tensor(right),
               "scale": (sx, sy), "image_size": (w, h), "P2": sample["P2"], "P3": sample["P3"],
               "flipped": sample["flipped"]}
        if self.train:
            t = scale_targets(sample["targets"], sx, sy)
            out["targets"] = {k: torch.from_numpy(np.ascontiguousarray(t[k])) for k in TARGET_KEYS}
        return out


def pad_batch(images: list[Tensor], pad_multiple: int) -> Tensor:
    """Zero-pad (3, h_i, w_i) images at the bottom/right to a common multiple of ``pad_multiple``."""
    h = max(int(im.shape[1]) for im in images)
    w = max(int(im.shape[2]) for im in images)
    h = -(-h // pad_multiple) * pad_multiple
    w = -(-w // pad_multiple) * pad_multiple
    out = images[0].new_zeros((len(images), 3, h, w))
    for i, im in enumerate(images):
        out[i, :, : im.shape[1], : im.shape[2]] = im
    return out


class Collate:
    """``collate_fn`` for a DataLoader: (left, right, targets list (or None), samples)."""

    def __init__(self, pad_multiple: int = 32) -> None:
        self.pad_multiple = pad_multiple

    def __call__(self, batch: list[dict]):
        left = pad_batch([b["left"] for b in batch], self.pad_multiple)
        right = pad_batch([b["right"] for b in batch], self.pad_multiple)
        targets = [b["targets"] for b in batch] if "targets" in batch[0] else None
        return left, right, targets, batch
