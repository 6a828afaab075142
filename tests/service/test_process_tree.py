"""service.process_tree: a process's descendants from /proc, their memory, stopping them in bounded time."""

from __future__ import annotations

import subprocess
import sys
import time

from service.process_tree import alive, descendants, stop, tree_rss_bytes

# a child that starts a grandchild which ignores SIGTERM: only the SIGKILL at the deadline stops it
_SCRIPT = ("import signal, subprocess, sys, time\n"
           "subprocess.Popen([sys.executable, '-c', 'import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
           "print(1, flush=True); time.sleep(60)'])\n"
           "time.sleep(60)\n")


def test_descendants_memory_and_a_bounded_stop() -> None:
    child = subprocess.Popen([sys.executable, "-c", _SCRIPT])
    try:
        deadline = time.monotonic() + 30
        while len(descendants(child.pid)) < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        grandchildren = descendants(child.pid)
        assert len(grandchildren) == 1 and "SIG_IGN" in next(iter(grandchildren.values()))
        family = [child.pid, *grandchildren]
        assert sorted(alive(family)) == sorted(family)
        assert tree_rss_bytes(child.pid) > tree_rss_bytes(next(iter(grandchildren))) > 0
        t0 = time.monotonic()
        stop(family, t0 + 1.0)
        assert time.monotonic() - t0 < 3.0
        child.wait(5)
        assert alive(family) == []
        assert tree_rss_bytes(child.pid) is None
    finally:
        child.kill()
