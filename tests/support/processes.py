"""Helpers of the Ray tests (marker ``ray``, ``make test-ray``, run by ``.ci/run`` with the ``ray`` extra).

Each test starts a real local Ray cluster through the console script, in its own session, and finds
the cluster's processes (GCS, raylet, workers, replicas) as the descendants of that command in /proc.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from service.process_tree import alive, descendants  # noqa: F401 - the tests' names for them

ROOT = Path(__file__).resolve().parents[2]

def cli_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_NUM_THREADS"] = "1"
    env.pop("RAY_ADDRESS", None)  # always the local cluster the command starts itself
    return env


def start_cli(args: list[str], log: Path) -> subprocess.Popen:
    fh = open(log, "wb")
    return subprocess.Popen([sys.executable, "-m", "stereo_rcnn", *args], cwd=ROOT, env=cli_env(), stdout=fh,
                            stderr=subprocess.STDOUT, start_new_session=True)


def wait_for_line(proc: subprocess.Popen, log: Path, text: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if text in log.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise AssertionError(f"exited with {proc.returncode} before {text!r}:\n{log.read_text()[-4000:]}")
        time.sleep(0.5)
    raise AssertionError(f"no {text!r} within {timeout_s} s:\n{log.read_text()[-4000:]}")


def stop_group(proc: subprocess.Popen) -> None:
    """Last resort of a failed test: the whole session of the command, so nothing outlives the test."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
