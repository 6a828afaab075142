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

ROOT = Path(__file__).resolve().parents[2]

def _proc_table() -> dict[int, tuple[int, str, str]]:
    """pid -> (ppid, state, command line) of every process now."""
    table = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        # the command name in parentheses may hold spaces: split after its last ')'
        fields = stat[stat.rindex(")") + 2:].split()
        table[int(entry)] = (int(fields[1]), fields[0], cmdline.strip())
    return table


def descendants(pid: int) -> dict[int, str]:
    """pid -> command line of every live (non-zombie) descendant of ``pid``."""
    table = _proc_table()
    children: dict[int, list[int]] = {}
    for p, (ppid, _state, _cmd) in table.items():
        children.setdefault(ppid, []).append(p)
    out, stack = {}, list(children.get(pid, []))
    while stack:
        p = stack.pop()
        ppid, state, cmd = table[p]
        if state != "Z":
            out[p] = cmd
        stack.extend(children.get(p, []))
    return out


def alive(pids) -> list[int]:
    """The pids of ``pids`` that are still running (zombies and reused pids of other programs excluded)."""
    table = _proc_table()
    return [p for p in pids if p in table and table[p][1] != "Z"]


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
