"""Docker HEALTHCHECK of the serving image: exit 0 when GET /readyz answers 200, else 1.

Standard library only (it runs every few seconds). The port and bind address are those of the
server: ``--port``/``--host`` on the server's command line (PID 1), else ``STEREO_RCNN_PORT`` /
``STEREO_RCNN_HOST``, else 8000 on loopback.
"""

from __future__ import annotations

import os
import sys
import urllib.error
import urllib.request
from pathlib import Path

_ANY_ADDRESS = {"", "0.0.0.0", "::", "[::]"}


def _server_option(argv: list[str], name: str) -> str | None:
    """Value of ``--name V`` or ``--name=V`` in the server's argv (the last one wins, as in argparse)."""
    value = None
    for i, tok in enumerate(argv):
        if tok == name and i + 1 < len(argv):
            value = argv[i + 1]
        elif tok.startswith(name + "="):
            value = tok.split("=", 1)[1]
    return value


def readyz_url() -> str:
    try:
        argv = Path("/proc/1/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        argv = []
    port = _server_option(argv, "--port") or os.environ.get("STEREO_RCNN_PORT") or "8000"
    host = _server_option(argv, "--host") or os.environ.get("STEREO_RCNN_HOST") or ""
    host = "127.0.0.1" if host in _ANY_ADDRESS else host
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return f"http://{host}:{int(port)}/readyz"


def main() -> int:
    url = "/readyz"
    try:
        url = readyz_url()
        with urllib.request.urlopen(url, timeout=4) as resp:  # noqa: S310 (fixed http URL)
            ok = resp.status == 200
    except (urllib.error.URLError, OSError, ValueError) as exc:
        print(f"healthcheck: {url}: {exc}", file=sys.stderr)
        return 1
    print(f"healthcheck: {url}: {'ready' if ok else 'not ready'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
