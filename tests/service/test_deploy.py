"""Deployment recipe: compose limits and exposure, the image's thread variables, and the Docker
health check turning unhealthy when /detect cannot be served (a real app, its queue stalled)."""

from __future__ import annotations

import importlib.util
import re
import time
from pathlib import Path

import httpx
import yaml
from tests.support.service import live_server, wait_ready

from service.app import create_app
from service.settings import ServiceSettings
from tests.support import REPO



def _interpolate_default(value: str) -> str:
    """compose's ``${NAME:-default}`` with NAME unset."""
    return re.sub(r"\$\{[A-Z0-9_]+:-([^}]*)\}", r"\1", value)


def test_compose_binds_loopback_and_limits_each_replica() -> None:
    doc = yaml.safe_load((REPO / "docker" / "compose.yml").read_text())
    assert len(doc["services"]) >= 1
    for name, svc in doc["services"].items():
        command = [_interpolate_default(str(c)) for c in svc["command"]]
        assert command[command.index("--host") + 1] == "127.0.0.1", name  # not 0.0.0.0 unless told
        assert svc["cap_drop"] == ["ALL"] and "no-new-privileges:true" in svc["security_opt"]
        assert svc["read_only"] is True and int(svc["pids_limit"]) > 0
        assert _interpolate_default(svc["mem_limit"]).endswith(("g", "m"))
        tmpfs = [_interpolate_default(t) for t in svc["tmpfs"]]
        assert any(t.startswith("/tmp:") and "size=" in t for t in tmpfs)


def test_image_pins_the_thread_pools() -> None:
    text = (REPO / "docker" / "Dockerfile").read_text()
    for var in ("OMP_NUM_THREADS=1", "OPENBLAS_NUM_THREADS=1", "MKL_NUM_THREADS=1", "STEREO_RCNN_OPENCV_THREADS=1"):
        assert var in text


def test_healthcheck_turns_unhealthy_when_detect_cannot_be_served(contract_model, monkeypatch) -> None:
    spec = importlib.util.spec_from_file_location("docker_healthcheck", REPO / "docker" / "healthcheck.py")
    hc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hc)
    monkeypatch.setattr(hc, "Path", lambda _: Path("/nonexistent/cmdline"))  # not in a container
    app = create_app(ServiceSettings(model=contract_model, max_concurrent=1, max_queue=1, stall_s=0.2))
    with live_server(app) as url:
        with httpx.Client(base_url=url, timeout=10) as c:
            wait_ready(c)
        monkeypatch.setenv("STEREO_RCNN_PORT", url.rsplit(":", 1)[1])
        monkeypatch.setenv("STEREO_RCNN_HOST", "127.0.0.1")
        assert hc.main() == 0
        limiter = app.state.limiter
        for _ in range(limiter.capacity):  # every place held, nothing finishing (stuck uploads or work)
            limiter.try_admit()
        time.sleep(0.4)
        assert hc.main() == 1
        with httpx.Client(base_url=url, timeout=10) as c:
            body = c.get("/readyz").json()
            assert body["error"]["code"] == "stalled"
        for _ in range(limiter.capacity):
            limiter.release()
        assert hc.main() == 0
