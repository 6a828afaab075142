"""``stereo-rcnn predict --model M --data DIR --ray``: the same files as the local run."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from tests.support.processes import ROOT, cli_env

from service.settings import default_model_path

pytestmark = pytest.mark.ray


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "stereo_rcnn", *args], cwd=ROOT, env=cli_env(),
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    out = tmp_path_factory.mktemp("ray_predict") / "synth"
    res = _cli("synth", "--out", str(out), "--count", "5", "--seed", "3", "--val-fraction", "0", "--no-progress")
    assert res.returncode == 0, res.stderr
    return out


def _without_timing(path) -> dict:
    doc = json.loads(path.read_text())
    doc.pop("timing_ms")
    return doc


def test_ray_predict_writes_the_local_runs_files(scenes, tmp_path) -> None:
    model = str(default_model_path())
    common = ["--model", model, "--data", str(scenes), "--split", "train", "--threads", "1"]
    local = _cli("predict", *common, "--out", str(tmp_path / "local"))
    assert local.returncode == 0, local.stderr
    distributed = _cli("predict", *common, "--out", str(tmp_path / "ray"), "--ray")
    assert distributed.returncode == 0, distributed.stderr
    assert "Ray actor(s)" in distributed.stdout
    # 5 frames x (txt, json), and each run's manifest (predict.json: the model and flags, for --resume)
    names = sorted(p.name for p in (tmp_path / "local").iterdir() if p.name != "predict.json")
    assert len(names) == 10
    assert sorted(p.name for p in (tmp_path / "ray").iterdir() if p.name != "predict.json") == names
    assert (tmp_path / "local" / "predict.json").is_file() and (tmp_path / "ray" / "predict.json").is_file()
    n_lines = 0
    for name in names:
        a, b = tmp_path / "local" / name, tmp_path / "ray" / name
        if name.endswith(".txt"):
            assert a.read_text() == b.read_text(), name
            n_lines += len(a.read_text().splitlines())
        else:
            assert _without_timing(a) == _without_timing(b), name
    assert n_lines > 0, "no objects at all: the comparison would prove nothing"


def test_ray_predict_bad_input_exits_2(scenes, tmp_path) -> None:
    res = _cli("predict", "--checkpoint", "x.pt", "--data", str(scenes), "--out", str(tmp_path / "o"), "--ray")
    assert res.returncode == 2 and "--model" in res.stderr and "Traceback" not in res.stderr
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    res = _cli("predict", "--model", str(bad), "--data", str(scenes), "--split", "train", "--out",
               str(tmp_path / "o"), "--ray")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
