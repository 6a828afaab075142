"""The REST API under uvicorn: what ``stereo-rcnn serve`` runs once its flags are settings.

One worker serves an app built here; ``workers > 1`` makes uvicorn start that many processes that
each build their app from the environment through the import string
``service.app:create_app_from_env`` (uvicorn needs an import string to spawn them), so the settings
are exported to the environment first.
"""

from __future__ import annotations

import os
from typing import Any

from service.request.decoder_env import set_decoder_limits
from service.settings import ServiceSettings, get_settings, oversubscription


def startup_warning(settings: ServiceSettings) -> str | None:
    """What is wrong but servable with ``settings`` (more threads than cores), else None. Raises
    ``FileNotFoundError`` for a missing model and ``ValueError`` for an oversubscription that
    ``strict_threads`` refuses."""
    if not settings.model.is_file():
        raise FileNotFoundError(f"model file not found: {settings.model} (use --model or STEREO_RCNN_MODEL)")
    problem = oversubscription(settings)
    if problem and settings.strict_threads:
        raise ValueError(f"--strict-threads: {problem}")
    return problem


def uvicorn_kwargs(settings: ServiceSettings) -> tuple[Any, dict[str, Any]]:
    """(app or import string, keyword arguments) for ``uvicorn.run``; exports the env for workers > 1."""
    # the service writes its own access line, with the request id (service.request.middleware)
    from service.logconfig import uvicorn_log_config
    from service.request.http_protocol import GuardedHttpToolsProtocol, configure_protocol

    configure_protocol(settings)
    common = {"host": settings.host, "port": settings.port, "log_level": settings.log_level,
              "access_log": False, "http": GuardedHttpToolsProtocol}
    log_config = uvicorn_log_config(settings.log_format)
    if log_config is not None:
        common["log_config"] = log_config
    if settings.workers == 1:
        from service.app import create_app

        return create_app(settings), common
    # worker processes rebuild the settings from the environment; a cached object from before is stale
    os.environ.update(settings.to_env())
    get_settings.cache_clear()
    return "service.app:create_app_from_env", {**common, "factory": True, "workers": settings.workers}


def run_server(settings: ServiceSettings) -> None:
    """Serve until uvicorn stops (Ctrl-C, SIGTERM)."""
    # before the app (and cv2) is imported: OpenCV reads its decoders' limits once, at import
    set_decoder_limits(settings.max_pixels, settings.max_side)
    import uvicorn

    app, kwargs = uvicorn_kwargs(settings)
    uvicorn.run(app, **kwargs)
