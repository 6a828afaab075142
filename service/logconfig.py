"""The service's own log lines: the ``service`` logger's handler, text or JSON, with the request id.

uvicorn configures only its own loggers, so without a handler here the service's INFO lines (model
loaded, 408s, access lines) were dropped. :func:`configure_logging` gives ``service`` (and its
children such as ``service.access``) one stderr handler; ``json`` format writes one JSON object a
line (``time``, ``level``, ``logger``, ``message``, ``request_id``, plus ``http`` on access lines).
The request id of the request being served lives in :data:`request_id_var` (set by
:class:`service.request.middleware.RequestIdMiddleware`; a context variable, so it follows the request into
worker threads started with ``anyio.to_thread``).
"""

from __future__ import annotations

import contextvars
import json
import logging
import sys
import time

request_id_var: contextvars.ContextVar[str] = contextvars.ContextVar("request_id", default="-")
_HANDLER_NAME = "stereo-rcnn"


class _RequestIdFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = request_id_var.get()
        return True


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        doc = {"time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
                       + f".{int(record.msecs):03d}Z",
               "level": record.levelname.lower(), "logger": record.name, "message": record.getMessage(),
               "request_id": getattr(record, "request_id", "-")}
        http = getattr(record, "http", None)
        if http is not None:
            doc["http"] = http
        if record.exc_info:
            doc["exception"] = self.formatException(record.exc_info)
        return json.dumps(doc, default=str)


def configure_logging(level: str = "info", fmt: str = "text") -> logging.Logger:
    """Give the ``service`` logger its handler (replacing the one of an earlier call) and level."""
    logger = logging.getLogger("service")
    for h in [h for h in logger.handlers if h.get_name() == _HANDLER_NAME]:
        logger.removeHandler(h)
    handler = logging.StreamHandler(sys.stderr)
    handler.set_name(_HANDLER_NAME)
    handler.addFilter(_RequestIdFilter())
    handler.setFormatter(JsonFormatter() if fmt == "json" else logging.Formatter(
        "%(asctime)s %(levelname)s %(name)s [%(request_id)s] %(message)s"))
    logger.addHandler(handler)
    logger.setLevel(level.upper())
    logger.propagate = False  # one line per record, not again through the root logger
    # the libraries' warnings (python-multipart, onnxruntime's Python side) in the same format: in
    # JSON mode, every line of the process parses
    root = logging.getLogger()
    for h in [h for h in root.handlers if h.get_name() == _HANDLER_NAME]:
        root.removeHandler(h)
    if fmt == "json":
        root_handler = logging.StreamHandler(sys.stderr)
        root_handler.set_name(_HANDLER_NAME)
        root_handler.addFilter(_RequestIdFilter())
        root_handler.setFormatter(JsonFormatter())
        root.addHandler(root_handler)
    return logger


def uvicorn_log_config(fmt: str) -> dict | None:
    """uvicorn's own ``log_config`` for the service's ``fmt``: in ``json`` its loggers (``uvicorn``,
    ``uvicorn.error``: startup, invalid HTTP requests) write JSON lines too, so that every line of the
    process parses; None keeps uvicorn's text format."""
    if fmt != "json":
        return None
    handler = {"class": "logging.StreamHandler", "formatter": "json", "stream": "ext://sys.stderr"}
    return {"version": 1, "disable_existing_loggers": False,
            "formatters": {"json": {"()": "service.logconfig.JsonFormatter"}},
            "handlers": {"stderr": handler},
            "loggers": {name: {"handlers": ["stderr"], "level": "INFO", "propagate": False}
                        for name in ("uvicorn", "uvicorn.error", "uvicorn.access")}}
