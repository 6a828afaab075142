"""kill -9 at any moment of `stereo-rcnn train`, even inside a checkpoint write: `--resume` goes on from
the last complete checkpoint and the run ends where an uninterrupted one would."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from geometry.synth.dataset import generate_dataset
from geometry.synth.settings import SynthSettings
from tests.support import REPO

ITERS = 8


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("crash_data")
    generate_dataset(root, 3, seed=5, val_fraction=0.0, progress=False,
                     settings=SynthSettings(image_scale=0.3, max_objects=5, z_range_m=(5.0, 25.0)))
    return root


def _args(data, run, *extra) -> list[str]:
    return ["train", "--data", str(data), "--preset", "tiny", "--out", str(run), "--train-split", "all",
            "--device", "cpu", "--threads", "1", "--val-every", "0", "--iters", str(ITERS),
            "--checkpoint-every", "1", "--log-every", "1", "--seed", "0", *extra]


# a child that runs `train` with torch.save patched to die (SIGKILL) halfway through its nth write
_DIE_IN_WRITE = """
import os, signal, sys, torch
n = int(sys.argv[1]); count = [0]; save = torch.save
def dying_save(obj, f, *a, **k):
    count[0] += 1
    if count[0] == n:
        import io
        buf = io.BytesIO(); save(obj, buf, *a, **k)
        f.write(buf.getvalue()[: len(buf.getvalue()) // 2]); f.flush()
        os.kill(os.getpid(), signal.SIGKILL)
    return save(obj, f, *a, **k)
torch.save = dying_save
from stereo_rcnn.cli import main
sys.exit(main(sys.argv[2:]))
"""


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


def _steps(run) -> list[int]:
    lines = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    return [x["step"] for x in lines if x["type"] == "train"]


def test_killed_inside_a_checkpoint_write_resumes_from_the_previous_one(data, tmp_path) -> None:
    run = tmp_path / "run"
    rc = subprocess.run([sys.executable, "-c", _DIE_IN_WRITE, "4", *_args(data, run)], env=_env(),
                        capture_output=True, timeout=300).returncode
    assert rc == -signal.SIGKILL
    # the fourth write died halfway: its temporary file is partial, last.pt is the third one, whole
    assert (run / "last.pt.tmp").is_file()
    ckpt = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    assert ckpt["step"] == 3
    done = subprocess.run([sys.executable, "-m", "stereo_rcnn.cli", *_args(data, run, "--resume")], env=_env(),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert torch.load(run / "last.pt", map_location="cpu", weights_only=False)["step"] == ITERS


def test_killed_at_random_moments_ends_like_an_uninterrupted_run(data, tmp_path) -> None:
    rng = np.random.default_rng(35)
    run = tmp_path / "run"
    for _ in range(3):  # three kill -9 at seeded random moments, each run resumed
        extra = ("--resume",) if (run / "last.pt").is_file() else ()
        proc = subprocess.Popen([sys.executable, "-m", "stereo_rcnn.cli", *_args(data, run, *extra)], env=_env(),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(float(rng.uniform(4.0, 9.0)))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
        if (run / "last.pt").is_file():
            torch.load(run / "last.pt", map_location="cpu", weights_only=False)  # always a whole checkpoint
    extra = ("--resume",) if (run / "last.pt").is_file() else ()
    done = subprocess.run([sys.executable, "-m", "stereo_rcnn.cli", *_args(data, run, *extra)], env=_env(),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    final = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    assert final["step"] == ITERS
    steps = _steps(run)
    assert steps[-1] == ITERS and set(range(1, ITERS + 1)) <= set(steps)
