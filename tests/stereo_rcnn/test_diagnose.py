"""`stereo-rcnn diagnose` with the packaged model: the table, the JSON and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import service
from geometry.eval.diagnose import VARIANTS
from geometry.synth.dataset import generate_dataset
from stereo_rcnn.cli import main

MODEL = Path(service.__file__).parent / "models" / "default.onnx"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("diagnose_cli")
    generate_dataset(out, 2, seed=5, val_fraction=1.0, progress=False)
    return out


def test_diagnose_writes_every_variant(dataset, tmp_path, capsys):
    out = tmp_path / "d.json"
    assert main(["diagnose", "--model", str(MODEL), "--data", str(dataset), "--json", str(out),
                 "--no-progress", "--threads", "1"]) == 0
    summary = json.loads(out.read_text())
    assert summary["frames"] == 2 and summary["detections"] >= summary["matched"] >= 1
    assert list(summary["variants"]) == list(VARIANTS)
    for row in summary["variants"].values():
        assert len(row["ap3d_0.7_r40"]) == 3 and 0.0 <= row["mean_iou3d_matched"] <= 1.0
    # perfect measurements of the matched cars cannot make their boxes worse on average
    v = summary["variants"]
    assert v["all"]["mean_iou3d_matched"] >= v["network"]["mean_iou3d_matched"] - 0.05
    table = capsys.readouterr().out.split("Network outputs")
    assert table[0].count("\n| ") == 1 + len(VARIANTS)
    # and how wrong each head of the matched detections is
    assert summary["outputs"]["matched"] == summary["matched"]
    assert set(summary["outputs"]["dimensions"]) == {"h", "w", "l"}
    assert "| dimension l |" in table[1] and "| box edge left x1 |" in table[1]


def test_diagnose_bad_input_exits_2(dataset, tmp_path, capsys):
    assert main(["diagnose", "--model", str(MODEL), "--data", str(dataset), "--limit", "0"]) == 2
    assert main(["diagnose", "--model", str(tmp_path / "none.onnx"), "--data", str(dataset)]) == 2
    assert main(["diagnose", "--model", str(MODEL), "--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("stereo-rcnn diagnose: error:") for line in err)
