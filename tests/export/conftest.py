"""One trained tiny model, exported once through the CLI (with --check and int8), shared by the
export tests: training a few dozen iterations makes the network emit real detections, and the
single export (the slow part, ~1 min) serves every test that needs a graph. The model has both
box regressors (``--box-target both``), so the graph has every output of ``OUTPUT_NAMES``; the
packaged label-box model covers graphs without the optional ones.

Under pytest-xdist the workers share one build (a file lock in the run's common temp folder), so
the suite does not train and export once per worker.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from filelock import FileLock

from geometry.synth.dataset import generate_dataset
from geometry.synth.settings import SynthSettings
from stereo_rcnn.cli import main

TRAIN_ITERS = 30


def _build(root: Path) -> dict:
    """Synthetic frames, a trained tiny checkpoint and its CLI export under ``root`` (once)."""
    done = root / "done.json"
    if done.is_file():
        return json.loads(done.read_text())
    data, run, out = root / "synth", root / "run", root / "exported"
    generate_dataset(data, 4, seed=11, val_fraction=0.25, progress=False, overwrite=True,
                     settings=SynthSettings(image_scale=0.5, max_objects=4, z_range_m=(6.0, 30.0)))
    rc = main(["train", "--data", str(data), "--preset", "tiny", "--out", str(run), "--iters", str(TRAIN_ITERS),
               "--train-split", "all", "--device", "cpu", "--log-every", "10", "--box-target", "both"])
    assert rc == 0
    out.mkdir(parents=True, exist_ok=True)
    record_path = out / "record.json"
    rc = main(["export", "--checkpoint", str(run / "last.pt"), "--out", str(out / "tiny.onnx"), "--check",
               "--quantize", "int8", "--calibration-data", str(data), "--calibration-count", "3",
               "--json", str(record_path)])
    built = {"rc": rc, "int8": str(out / "tiny.onnx"), "fp32": str(out / "tiny.fp32.onnx"),
             "record": json.loads(record_path.read_text()) if record_path.is_file() else None,
             "checkpoint": str(run / "last.pt"), "calibration": str(data)}
    done.write_text(json.dumps(built))
    return built


@pytest.fixture(scope="session")
def exported(tmp_path_factory) -> dict:
    """``{"rc", "int8", "fp32", "record", "checkpoint", "calibration"}`` of one CLI export (paths)."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        shared = tmp_path_factory.getbasetemp().parent / "export_fixture"  # common to this run's workers
        shared.mkdir(exist_ok=True)
        with FileLock(str(shared) + ".lock"):
            built = _build(shared)
    else:
        built = _build(tmp_path_factory.mktemp("export_fixture"))
    return {k: (Path(v) if k in ("int8", "fp32", "checkpoint", "calibration") else v) for k, v in built.items()}
