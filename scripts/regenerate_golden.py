"""Rewrite tests/data/layout_golden/ with the packaged model: only for a change that is meant to change
the answers (a new default model, a new pipeline stage); say so in CHANGELOG.md.

    python scripts/regenerate_golden.py

Writes what ``tests/test_golden_outputs.py`` compares against: ``/detect`` on the demo pair (JSON and
``format=kitti``) and ``predict --model`` on ``synth --count 6 --seed 11 --val-fraction 1.0`` (whose
files' SHA-256 it keeps too), each with one onnxruntime thread, as the test runs them.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

from tests.test_golden_outputs import GOLDEN, _sha256_listing, demo_answers, synth_and_predict


def main() -> int:
    doc, kitti = demo_answers()
    (GOLDEN / "demo_detect.json").write_text(json.dumps(doc, indent=1) + "\n")
    (GOLDEN / "demo_detect.kitti.txt").write_text(kitti)
    with tempfile.TemporaryDirectory() as tmp:
        data, out = Path(tmp) / "synth", Path(tmp) / "pred"
        synth_and_predict(data, out)
        (GOLDEN / "synth.sha256").write_text(_sha256_listing(data))
        shutil.rmtree(GOLDEN / "predict")
        (GOLDEN / "predict").mkdir()
        for p in sorted(out.iterdir()):
            if p.suffix in (".json", ".txt") and p.name != "predict.json":
                shutil.copy(p, GOLDEN / "predict" / p.name)
    print(f"rewrote {GOLDEN}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
