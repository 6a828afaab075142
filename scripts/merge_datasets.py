"""One KITTI-layout training folder from several, by symbolic links (no copy):

    python scripts/merge_datasets.py OUT SRC:PREFIX:REPEAT [SRC:PREFIX:REPEAT ...]

Every frame of each SRC (``training/{image_2,image_3,label_2,calib}``) is linked into OUT under
``PREFIX + its id``, and ``OUT/ImageSets/train.txt`` lists it REPEAT times (so one set can weigh
more in an epoch), e.g. ``mix train600:k:2 rigs:r:1``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

_FILES = (("image_2", "png"), ("image_3", "png"), ("label_2", "txt"), ("calib", "txt"))


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    out, ids = Path(argv[0]), []
    for sub, _ in _FILES:
        (out / "training" / sub).mkdir(parents=True, exist_ok=True)
    (out / "ImageSets").mkdir(parents=True, exist_ok=True)
    for spec in argv[1:]:
        try:
            src, prefix, repeat = spec.rsplit(":", 2)
            repeat = int(repeat)
        except ValueError:
            print(f"merge_datasets: {spec!r} is not SRC:PREFIX:REPEAT", file=sys.stderr)
            return 2
        frames = sorted(p.stem for p in (Path(src) / "training" / "image_2").glob("*.png"))
        if not frames:
            print(f"merge_datasets: {src} has no training/image_2/*.png", file=sys.stderr)
            return 2
        for frame in frames:
            for sub, ext in _FILES:
                link = out / "training" / sub / f"{prefix}{frame}.{ext}"
                if not link.exists():
                    os.symlink((Path(src) / "training" / sub / f"{frame}.{ext}").resolve(), link)
        ids += [f"{prefix}{frame}" for frame in frames] * repeat
    (out / "ImageSets" / "train.txt").write_text("".join(i + "\n" for i in ids))
    print(f"{out}: {len(ids)} entries")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
