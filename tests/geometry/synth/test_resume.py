"""`synth --resume`: an interrupted render (killed at a random frame, or inside a file write) finished
by a second run gives the files of an uninterrupted one; another dataset in the folder is refused."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time

import numpy as np

from stereo_rcnn.cli import main
from tests.support import REPO

ARGS = ["--count", "6", "--seed", "4", "--image-scale", "0.3", "--val-fraction", "0.5", "--no-progress"]

_DIE_IN_WRITE = """
import os, signal, sys
import geometry.synth.dataset as dataset
n = int(sys.argv[1]); count = [0]; replace = dataset._replace_with
def dying(path, data):
    count[0] += 1
    if count[0] == n:
        path.with_name(path.name + ".tmp").write_bytes(data[: len(data) // 2])
        os.kill(os.getpid(), signal.SIGKILL)
    replace(path, data)
dataset._replace_with = dying
from stereo_rcnn.cli import main
sys.exit(main(sys.argv[2:]))
"""


def _files(root) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.name.endswith(".tmp")}


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO)}


def test_resumed_renders_equal_an_uninterrupted_one(tmp_path) -> None:
    reference = tmp_path / "reference"
    assert main(["synth", "--out", str(reference), *ARGS]) == 0
    expected = _files(reference)
    # killed inside the 7th file write (the second frame's third file)
    died = tmp_path / "died"
    rc = subprocess.run([sys.executable, "-c", _DIE_IN_WRITE, "7", "synth", "--out", str(died), *ARGS],
                        env=_env(), capture_output=True, timeout=300).returncode
    assert rc == -signal.SIGKILL and list(died.rglob("*.tmp"))
    assert main(["synth", "--out", str(died), *ARGS, "--resume"]) == 0
    assert _files(died) == expected
    # killed after a seeded random number of frames
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "stereo_rcnn.cli", "synth", "--out", str(killed), *ARGS],
                            env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    frames = int(np.random.default_rng(39).integers(1, 5))
    deadline = time.monotonic() + 120
    while (len(list((killed / "training" / "calib").glob("*.txt"))) < frames if (killed / "training").is_dir() else True) \
            and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert main(["synth", "--out", str(killed), *ARGS, "--resume"]) == 0
    assert _files(killed) == expected


def test_resume_refuses_another_dataset(tmp_path, capsys) -> None:
    out = tmp_path / "out"
    assert main(["synth", "--out", str(out), *ARGS]) == 0
    other = ["--count", "7", *ARGS[2:]]
    assert main(["synth", "--out", str(out), *other, "--resume"]) == 2
    assert "count" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "none"), *ARGS, "--resume"]) == 2
