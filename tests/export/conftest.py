"""One trained tiny model, exported once through the CLI (with --check and int8), shared by the
export tests: training a few dozen iterations makes the network emit real detections, and the
single export (the slow part, ~1 min) serves every test that needs a graph."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from model.data.synth import SynthSettings, generate_dataset
from stereo_rcnn.cli import main

TRAIN_ITERS = 30


@pytest.fixture(scope="session")
def export_synth(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("export_synth")
    generate_dataset(root, 4, seed=11, val_fraction=0.25, progress=False, overwrite=True,
                     settings=SynthSettings(image_scale=0.5, max_objects=4, z_range_m=(6.0, 30.0)))
    return root


@pytest.fixture(scope="session")
def tiny_checkpoint(export_synth, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("export_run")
    rc = main(["train", "--data", str(export_synth), "--preset", "tiny", "--out", str(run),
               "--iters", str(TRAIN_ITERS), "--train-split", "all", "--device", "cpu", "--log-every", "10"])
    assert rc == 0
    return run / "last.pt"


@pytest.fixture(scope="session")
def exported(tiny_checkpoint, export_synth, tmp_path_factory) -> dict:
    """``{"rc", "int8", "fp32", "record", "checkpoint", "calibration"}`` of one CLI export."""
    out = tmp_path_factory.mktemp("exported")
    record_path = out / "record.json"
    rc = main(["export", "--checkpoint", str(tiny_checkpoint), "--out", str(out / "tiny.onnx"), "--check",
               "--quantize", "int8", "--calibration-data", str(export_synth), "--calibration-count", "3",
               "--json", str(record_path)])
    return {"rc": rc, "int8": out / "tiny.onnx", "fp32": out / "tiny.fp32.onnx",
            "record": json.loads(record_path.read_text()) if record_path.is_file() else None,
            "checkpoint": tiny_checkpoint, "calibration": export_synth}
