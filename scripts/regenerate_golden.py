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
import subprocess
import sys
import tempfile
from pathlib import Path

from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import ServiceSettings, default_model_path, demo_dir
from tests.support.service import detect_files, wait_ready
from tests.test_golden_outputs import GOLDEN, _sha256_listing


def main() -> int:
    d = demo_dir()
    files = detect_files((d / "left.png").read_bytes(), (d / "right.png").read_bytes(), (d / "calib.txt").read_text())
    with TestClient(create_app(ServiceSettings(model=default_model_path(), threads=1))) as client:
        wait_ready(client, timeout_s=120)
        doc = client.post("/detect", files=files)
        kitti = client.post("/detect", files=files, params={"format": "kitti"})
    (GOLDEN / "demo_detect.json").write_text(json.dumps(doc.json(), indent=1) + "\n")
    (GOLDEN / "demo_detect.kitti.txt").write_text(kitti.text)
    cli = [sys.executable, "-m", "stereo_rcnn"]
    with tempfile.TemporaryDirectory() as tmp:
        data, out = Path(tmp) / "synth", Path(tmp) / "pred"
        subprocess.run([*cli, "synth", "--out", str(data), "--count", "6", "--seed", "11", "--val-fraction", "1.0",
                        "--no-progress"], check=True, capture_output=True)
        (GOLDEN / "synth.sha256").write_text(_sha256_listing(data))
        subprocess.run([*cli, "predict", "--model", str(default_model_path()), "--data", str(data), "--split", "val",
                        "--out", str(out), "--threads", "1"], check=True, capture_output=True)
        shutil.rmtree(GOLDEN / "predict")
        (GOLDEN / "predict").mkdir()
        for p in sorted(out.iterdir()):
            if p.suffix in (".json", ".txt") and p.name != "predict.json":
                shutil.copy(p, GOLDEN / "predict" / p.name)
    print(f"rewrote {GOLDEN}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
