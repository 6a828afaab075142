"""A process and its descendants, read from /proc (Linux): who to stop at shutdown, what a tree holds.

Used by ``ray-serve`` to stop whatever of the local cluster it started outlives ``ray.shutdown``,
and by the soak benchmark to sum a server's resident memory over its worker processes.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path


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
        _ppid, state, cmd = table[p]
        if state != "Z":
            out[p] = cmd
        stack.extend(children.get(p, []))
    return out


def alive(pids) -> list[int]:
    """The pids of ``pids`` that are still running (zombies excluded)."""
    table = _proc_table()
    return [p for p in pids if p in table and table[p][1] != "Z"]


def tree_rss_bytes(pid: int) -> int | None:
    """Resident memory of ``pid`` and its descendants (None when ``pid`` is gone)."""
    total = None
    for p in [pid, *descendants(pid)]:
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total = (total or 0) + int(line.split()[1]) * 1024
        except OSError:
            continue
    return total


def stop(pids, deadline: float) -> None:
    """SIGTERM ``pids``, then SIGKILL those still alive at ``deadline`` (a ``time.monotonic()`` value)."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for p in alive(pids):
            try:
                os.kill(p, sig)
            except (ProcessLookupError, PermissionError):
                pass
        while alive(pids) and time.monotonic() < (deadline if sig == signal.SIGTERM else deadline + 1.0):
            time.sleep(0.05)
