"""The packaged model's answers, compared with files written by an earlier release of the code.

``tests/data/layout_golden`` was written with the shipped model before the package layout changed:
``/detect`` on the demo pair (JSON and ``format=kitti``), and ``stereo-rcnn predict --model`` on a
6-frame synthetic set (``synth --count 6 --seed 11 --val-fraction 1.0``, whose files' SHA-256 are
kept too). A change of code that is meant to keep behaviour must keep these: timing fields left
out, numbers equal to 1e-4. Regenerate them only with a change that is meant to change the answers
(a new default model, a new pipeline stage), and say so in the changelog.
"""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import ServiceSettings, default_model_path, demo_dir
from tests.support import TEST_DATA
from tests.support.service import detect_files, wait_ready

GOLDEN = TEST_DATA / "layout_golden"
TOLERANCE = 1e-4


def _without_timing(value):
    if isinstance(value, dict):
        return {k: _without_timing(v) for k, v in value.items() if k != "timing_ms"}
    if isinstance(value, list):
        return [_without_timing(v) for v in value]
    return value


def assert_same(actual, expected, where: str = "$") -> None:
    """Equal structure and strings; numbers equal to TOLERANCE (absolute, or relative for large ones)."""
    if isinstance(expected, dict):
        assert isinstance(actual, dict) and sorted(actual) == sorted(expected), (where, sorted(actual), sorted(expected))
        for k in expected:
            assert_same(actual[k], expected[k], f"{where}.{k}")
    elif isinstance(expected, list):
        assert isinstance(actual, list) and len(actual) == len(expected), (where, actual, expected)
        for i, (a, e) in enumerate(zip(actual, expected)):
            assert_same(a, e, f"{where}[{i}]")
    elif isinstance(expected, (int, float)) and not isinstance(expected, bool):
        assert isinstance(actual, (int, float)) and not isinstance(actual, bool), (where, actual, expected)
        assert math.isclose(actual, expected, rel_tol=TOLERANCE, abs_tol=TOLERANCE), (where, actual, expected)
    else:
        assert actual == expected, (where, actual, expected)


def assert_same_kitti_lines(actual: str, expected: str) -> None:
    a_lines, e_lines = actual.splitlines(), expected.splitlines()
    assert len(a_lines) == len(e_lines), (actual, expected)
    for a, e in zip(a_lines, e_lines):
        a_tok, e_tok = a.split(), e.split()
        assert a_tok[0] == e_tok[0] and len(a_tok) == len(e_tok), (a, e)
        assert_same([float(t) for t in a_tok[1:]], [float(t) for t in e_tok[1:]], e)


def test_the_assertions_can_fail() -> None:
    with pytest.raises(AssertionError):
        assert_same({"a": [1.0, 2.0]}, {"a": [1.0, 2.001]})
    with pytest.raises(AssertionError):
        assert_same_kitti_lines("Car 0 0 1.0", "Car 0 0 1.01")
    assert_same({"a": [1.0, 2.0], "timing_ms": 1}, {"a": [1.0, 2.00005], "timing_ms": 1})


def demo_answers() -> tuple[dict, str]:
    """``/detect`` on the demo pair with the packaged model and one thread: (JSON document, KITTI lines)."""
    d = demo_dir()
    files = detect_files((d / "left.png").read_bytes(), (d / "right.png").read_bytes(), (d / "calib.txt").read_text())
    with TestClient(create_app(ServiceSettings(model=default_model_path(), threads=1))) as client:
        wait_ready(client, timeout_s=120)
        doc = client.post("/detect", files=files)
        kitti = client.post("/detect", files=files, params={"format": "kitti"})
    assert doc.status_code == 200 and kitti.status_code == 200
    return doc.json(), kitti.text


def synth_and_predict(data: Path, out: Path) -> None:
    """``synth --count 6 --seed 11 --val-fraction 1.0`` into ``data``, ``predict --model`` (packaged, one
    thread) into ``out``."""
    cli = [sys.executable, "-m", "stereo_rcnn"]
    subprocess.run([*cli, "synth", "--out", str(data), "--count", "6", "--seed", "11", "--val-fraction", "1.0",
                    "--no-progress"], check=True, capture_output=True, timeout=300)
    subprocess.run([*cli, "predict", "--model", str(default_model_path()), "--data", str(data), "--split", "val",
                    "--out", str(out), "--threads", "1"], check=True, capture_output=True, timeout=600)


def test_detect_on_the_demo_pair_is_unchanged() -> None:
    doc, kitti = demo_answers()
    expected = json.loads((GOLDEN / "demo_detect.json").read_text())
    assert_same(_without_timing(doc), _without_timing(expected))
    assert_same_kitti_lines(kitti, (GOLDEN / "demo_detect.kitti.txt").read_text())


def _sha256_listing(root: Path) -> str:
    lines = [f"{hashlib.sha256(p.read_bytes()).hexdigest()}  ./{p.relative_to(root).as_posix()}"
             for p in sorted(root.rglob("*")) if p.is_file()]
    return "\n".join(sorted(lines, key=lambda line: line.split("  ", 1)[1])) + "\n"


def test_synth_and_predict_write_the_same_files(tmp_path: Path) -> None:
    data, out = tmp_path / "synth", tmp_path / "pred"
    synth_and_predict(data, out)
    expected_listing = sorted((GOLDEN / "synth.sha256").read_text().splitlines(), key=lambda x: x.split("  ", 1)[1])
    assert _sha256_listing(data).splitlines() == expected_listing
    expected_dir = GOLDEN / "predict"
    written = sorted(p.name for p in out.iterdir() if p.suffix in (".json", ".txt") and p.name != "predict.json")
    assert written == sorted(p.name for p in expected_dir.iterdir())
    for name in written:
        if name.endswith(".json"):
            assert_same(_without_timing(json.loads((out / name).read_text())),
                        _without_timing(json.loads((expected_dir / name).read_text())), name)
        else:
            assert_same_kitti_lines((out / name).read_text(), (expected_dir / name).read_text())
