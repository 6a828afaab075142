"""A full-size file in the release's format with random weights (the release's init scales):
what ``stereo-rcnn import-official`` reads, for measuring the whole official path (import, export,
serve) on a machine without the released file. Its detections are meaningless.

    python -m bench.experiments.official_release_file --out /tmp/official/stereo_rcnn_random.pth [--preset official] [--seed 0]

About 420 MB for the ``official`` preset: write it outside the repository.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--preset", default="official", choices=("official", "official-tiny"))
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    from model.config import get_preset
    from model.official.importer import expected_shapes, random_release_state
    from model.official.release_file import save_release_file

    t0 = time.perf_counter()
    state = random_release_state(expected_shapes(get_preset(args.preset)), seed=args.seed)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_release_file(out, state)
    print(json.dumps({"out": str(out), "keys": len(state), "parameters": sum(t.numel() for t in state.values()),
                      "bytes": out.stat().st_size, "seconds": round(time.perf_counter() - t0, 1)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
