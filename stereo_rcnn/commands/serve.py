"""``stereo-rcnn serve``: the REST API under uvicorn.

Command-line values override the ``STEREO_RCNN_*`` environment, which overrides the defaults of
:class:`service.settings.ServiceSettings`; :mod:`service.server` runs them (``--workers N``: N
uvicorn processes).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from pydantic import ValidationError

from service.inference.backends import BACKENDS, DEFAULT_BACKEND
from service.request.decoder_env import DEFAULT_MAX_PIXELS, DEFAULT_MAX_SIDE
from service.server import run_server, startup_warning
from service.settings import ServiceSettings

# CLI option dest -> settings field (None values are left to the environment / defaults)
_OPTIONS = ("model", "backend", "host", "port", "workers", "threads", "inter_op_threads", "max_concurrent", "max_queue",
            "max_upload_bytes", "max_pixels", "max_side", "score_threshold", "min_score_3d", "log_level", "log_format",
            "opencv_threads", "strict_threads", "min_upload_rate", "test_time_flip")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help="ONNX model (default: $STEREO_RCNN_MODEL or the packaged lite model)")
    p.add_argument("--backend", choices=BACKENDS,
                   help=f"inference backend (default: $STEREO_RCNN_BACKEND or {DEFAULT_BACKEND}; docs/SERVICE.md)")
    p.add_argument("--host", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="TCP port (default 8000; 0 picks a free one)")
    p.add_argument("--workers", type=int, help="uvicorn worker processes (default 1)")
    p.add_argument("--threads", type=int, help="onnxruntime intra-op threads per worker (default 2)")
    p.add_argument("--inter-op-threads", type=int, help="onnxruntime inter-op threads (default 1)")
    p.add_argument("--max-concurrent", type=int, help="inferences running at once per worker (default 1)")
    p.add_argument("--max-queue", type=int, help="requests waiting for a slot before 503 (default 8)")
    p.add_argument("--max-upload-bytes", type=int, help="request body limit in bytes (default 32 MiB)")
    p.add_argument("--max-pixels", type=int, help=f"pixel limit per image (default {DEFAULT_MAX_PIXELS / 1e6:g}e6)")
    p.add_argument("--max-side", type=int, help=f"side limit per image in pixels (default {DEFAULT_MAX_SIDE})")
    p.add_argument("--score-threshold", type=float, help="default minimum detection score of `objects`")
    p.add_argument("--min-score-3d", type=float,
                   help="default minimum 3D confidence of `objects` (default: the model's recommendation)")
    p.add_argument("--log-level", choices=("critical", "error", "warning", "info", "debug"),
                   help="log level of uvicorn and the service")
    p.add_argument("--log-format", choices=("text", "json"), help="service log lines (default text)")
    p.add_argument("--opencv-threads", type=int, help="OpenCV threads per worker (default 1)")
    p.add_argument("--strict-threads", action="store_const", const=True,
                   help="refuse to start when workers x max-concurrent x threads exceed the cores")
    p.add_argument("--test-time-flip", action="store_const", const=True,
                   help="run the network on the flipped pair too and average the boxes (about 2x network time)")
    p.add_argument("--min-upload-rate", type=int,
                   help="bytes/s an upload must average after its first STEREO_RCNN_UPLOAD_GRACE_S seconds (default 10), else 408 (default 65536; 0: off)")


def settings_from_args(args: argparse.Namespace) -> ServiceSettings:
    """Settings from the environment with the options given on the command line on top.

    Raises ValueError naming the first invalid option."""
    overrides: dict[str, Any] = {k: getattr(args, k) for k in _OPTIONS if getattr(args, k, None) is not None}
    try:
        return ServiceSettings(**overrides)
    except ValidationError as exc:
        err = exc.errors()[0]
        name = ".".join(str(p) for p in err.get("loc", ())) or "settings"
        raise ValueError(f"--{name.replace('_', '-')}: {err.get('msg')}") from None


def run(args: argparse.Namespace) -> int:
    settings = settings_from_args(args)
    problem = startup_warning(settings)
    if problem:  # once here, not in each worker process
        print(f"stereo-rcnn serve: warning: {problem}", file=sys.stderr)
    run_server(settings)
    return 0
