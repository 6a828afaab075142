"""A KITTI-layout dataset folder, read-only.

Layout (KITTI object benchmark; ``synth`` writes the same)::

    ROOT/training/{image_2,image_3,calib,label_2}/NNNNNN.{png,txt}
    ROOT/ImageSets/{train,val}.txt

``label_2`` is optional (test sets have none).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from geometry.calib import KittiCalib, read_calib
from geometry.errors import GeometryError
from geometry.kitti.labels import KittiObject, read_labels


class DatasetError(GeometryError):
    """A dataset folder is missing a part or names a frame that is not there."""


def png_size(path: str | Path) -> tuple[int, int]:
    """(W, H) of an image file, from the PNG header (no decoding); other formats are decoded."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(24)
    except OSError as exc:
        raise DatasetError(f"cannot read image {path}: {exc}") from None
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"cannot decode image {path}")
    return int(img.shape[1]), int(img.shape[0])


class KittiFolder:
    def __init__(self, root: str | Path, subset: str = "training") -> None:
        self.root = Path(root)
        self.dir = self.root / subset
        if not (self.dir / "image_2").is_dir():
            raise DatasetError(f"{self.root}: not a KITTI-layout folder (no {subset}/image_2)")

    def split_ids(self, split: str | Path | None = None) -> list[str]:
        """Frame ids of a split: a name under ImageSets (``val``), a path to a list file, or
        ``None``/``"all"`` for every frame in image_2."""
        if split is None or split == "all":
            return sorted(p.stem for p in (self.dir / "image_2").glob("*.png"))
        # a name under ImageSets wins over a same-named file in the working directory
        named = self.root / "ImageSets" / f"{split}.txt"
        path = named if isinstance(split, str) and named.is_file() else Path(split)
        if not path.is_file():
            raise DatasetError(f"split {split!r}: neither a file nor {named}")
        return [line.strip() for line in path.read_text().splitlines() if line.strip()]

    def left_path(self, frame_id: str) -> Path:
        return self._existing(self.dir / "image_2" / f"{frame_id}.png")

    def right_path(self, frame_id: str) -> Path:
        return self._existing(self.dir / "image_3" / f"{frame_id}.png")

    def calib(self, frame_id: str) -> KittiCalib:
        return read_calib(self._existing(self.dir / "calib" / f"{frame_id}.txt"))

    def has_labels(self) -> bool:
        return (self.dir / "label_2").is_dir()

    def label_path(self, frame_id: str) -> Path:
        return self.dir / "label_2" / f"{frame_id}.txt"

    def labels(self, frame_id: str) -> list[KittiObject]:
        return read_labels(self._existing(self.label_path(frame_id)))

    def read_left(self, frame_id: str) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        return read_rgb(self.left_path(frame_id))

    def read_right(self, frame_id: str) -> np.ndarray:
        return read_rgb(self.right_path(frame_id))

    @staticmethod
    def _existing(path: Path) -> Path:
        if not path.is_file():
            raise DatasetError(f"missing file {path}")
        return path


def select_frames(folder: KittiFolder, split: str | Path | None, limit: int | None = None) -> list[str]:
    """The frames a command runs on: ``split`` of ``folder`` (:meth:`KittiFolder.split_ids`), the first
    ``limit`` of them. :class:`DatasetError` for a ``limit`` below 1 or a selection without frames."""
    frame_ids = folder.split_ids(split)
    if limit is not None:
        if limit < 1:
            raise DatasetError(f"--limit must be >= 1, got {limit}")
        frame_ids = frame_ids[:limit]
    if not frame_ids:
        raise DatasetError(f"split {split!r} of {folder.root} has no frames")
    return frame_ids


def read_rgb(path: str | Path) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 RGB (gray is replicated, alpha dropped, 16 bit scaled)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"cannot decode image {path}")
    return to_rgb8(img)


def to_rgb8(img: np.ndarray) -> np.ndarray:
    """An OpenCV-decoded image (gray, BGR or BGRA; 8 or 16 bit) -> (H, W, 3) uint8 RGB."""
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise DatasetError(f"unsupported image dtype {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 4:
        img = img[:, :, :3]
    elif img.shape[2] == 1:
        return np.repeat(img, 3, axis=2)
    return np.ascontiguousarray(img[:, :, ::-1])
