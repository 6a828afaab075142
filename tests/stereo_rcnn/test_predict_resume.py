"""`predict --resume`: killed at a random moment or inside a file write, resumed, the output folder is
what an uninterrupted run writes (timing fields aside); another model or other flags are refused."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from geometry.synth.dataset import generate_dataset
from geometry.synth.settings import SynthSettings
from stereo_rcnn.cli import main
from tests.support import REPO

MODEL = REPO / "service" / "models" / "default.onnx"

# a child that runs the command with the atomic writer dying (SIGKILL) halfway through its nth file
_DIE_IN_WRITE = """
import os, signal, sys
import geometry.kitti.predictions as predictions
n = int(sys.argv[1]); count = [0]; write = predictions._write_atomic
def dying_write(path, text):
    count[0] += 1
    if count[0] == n:
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text[: len(text) // 2])
        os.kill(os.getpid(), signal.SIGKILL)
    write(path, text)
predictions._write_atomic = dying_write
from stereo_rcnn.cli import main
sys.exit(main(sys.argv[2:]))
"""


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("predict_resume")
    generate_dataset(root, 8, seed=9, val_fraction=1.0, progress=False,
                     settings=SynthSettings(image_scale=0.6, max_objects=4))
    return root


def _args(data, out, *extra) -> list[str]:
    return ["predict", "--model", str(MODEL), "--data", str(data), "--out", str(out), "--threads", "1", *extra]


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


def _outputs(out) -> dict:
    """Every result file, the JSON documents without their timing fields."""
    files = {}
    for path in sorted(out.iterdir()):
        if path.suffix == ".txt":
            files[path.name] = path.read_text()
        elif path.suffix == ".json" and path.name != "predict.json":
            doc = json.loads(path.read_text())
            doc.pop("timing_ms", None)
            files[path.name] = doc
    return files


@pytest.fixture(scope="module")
def reference(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("reference")
    assert main(_args(data, out)) == 0
    return _outputs(out)


def test_killed_inside_a_write_then_resumed(data, tmp_path, reference) -> None:
    out = tmp_path / "out"
    rc = subprocess.run([sys.executable, "-c", _DIE_IN_WRITE, "6", *_args(data, out)], env=_env(),
                        capture_output=True, timeout=300).returncode
    assert rc == -signal.SIGKILL
    assert list(out.glob("*.tmp"))  # the write it died in left only a temporary file
    assert main(_args(data, out, "--resume")) == 0
    assert _outputs(out) == reference


def test_killed_at_a_random_moment_then_resumed(data, tmp_path, reference) -> None:
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "stereo_rcnn.cli", *_args(data, out)], env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    kill_after = int(np.random.default_rng(39).integers(1, 6))  # frames written before the kill
    while len(list(out.glob("0*.json"))) < kill_after and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert main(_args(data, out, "--resume")) == 0
    assert _outputs(out) == reference


def test_resume_refuses_other_flags_or_another_model(data, tmp_path, capsys) -> None:
    out = tmp_path / "out"
    assert main(_args(data, out, "--limit", "2")) == 0
    assert main(_args(data, out, "--limit", "3", "--resume")) == 2
    assert "--limit 2 -> 3" in capsys.readouterr().err
    other = tmp_path / "other.onnx"
    other.write_bytes(MODEL.read_bytes() + b"\0")
    assert main(["predict", "--model", str(other), "--data", str(data), "--out", str(out), "--threads", "1",
                 "--limit", "2", "--resume"]) == 2
    assert "another model" in capsys.readouterr().err
    assert main(_args(data, tmp_path / "empty", "--resume")) == 2
    assert "nothing to resume" in capsys.readouterr().err
