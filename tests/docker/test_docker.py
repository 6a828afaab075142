"""The serving image, built and run with a real Docker engine (marker ``docker``; ``make test-docker``).

Needs root-level access to a running Docker engine (``.ci/run`` installs Debian's docker.io and
starts dockerd) and, unless ``STEREO_RCNN_DOCKER_BASE`` names a base image that already exists
(e.g. ``python:3.11-slim`` on a machine with a registry), debootstrap: the base image
``stereo-rcnn-base:local`` is then built from this machine's Debian mirror by docker/build_base.sh
and kept for later runs.

Everything runs on the host network (``--network host``): the build's pip reaches the package
index exactly as the host's pip does (its index, proxy and CA settings are passed as build args),
and the containers listen on free loopback ports; nothing is sent to the docker bridge.

What is proven:
- the image builds from docker/Dockerfile on the local base; it is < 800 MB, runs as a non-root
  uid, holds no torch, and its CMD/HEALTHCHECK are the documented ones;
- with its baked-in default model, the container becomes ``healthy`` (its own HEALTHCHECK on
  /readyz) and answers POST /detect on the committed demo pair exactly as the in-process app
  (``service.app.create_app``) does with the same model file;
- a model mounted from a volume and selected with STEREO_RCNN_MODEL is served the same way.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from tests.support import REPO

pytestmark = pytest.mark.docker

DOCKERFILE = REPO / "docker" / "Dockerfile"
BUILD_BASE = REPO / "docker" / "build_base.sh"
LOCAL_BASE = "stereo-rcnn-base:local"
SYSTEM_CA_BUNDLE = "/etc/ssl/certs/ca-certificates.crt"
# 545 MB before numba (the geometry's kernels, docs/DOCKER.md "Size and start-up"): 759 MB
SIZE_LIMIT_BYTES = 800_000_000
HEALTHY_TIMEOUT_S = 180.0
# The same onnxruntime thread count in the container and in-process, so that both run the same kernels.
THREADS = 1


def _docker(*args: str, timeout: float = 600, check: bool = True, **kw) -> subprocess.CompletedProcess:
    proc = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout, **kw)
    if check and proc.returncode != 0:
        raise AssertionError(f"docker {' '.join(args[:3])} ... failed ({proc.returncode}):\n"
                             f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


def _image_exists(tag: str) -> bool:
    return _docker("image", "inspect", tag, check=False).returncode == 0


# --- the host's pip settings, replicated in the build ------------------------------------------

def host_pip_settings() -> dict[str, str]:
    """The host pip's effective settings (config files, then PIP_* env on top), by option name."""
    proc = subprocess.run([sys.executable, "-m", "pip", "config", "list"], capture_output=True, text=True,
                          timeout=60, check=True)
    files: dict[str, str] = {}
    env: dict[str, str] = {}
    for line in proc.stdout.splitlines():
        m = re.fullmatch(r"([^=]+)\.([a-z0-9-]+)='(.*)'", line.strip())
        if m:
            (env if m.group(1) == ":env:" else files)[m.group(2)] = m.group(3)
    return {**files, **env}


def _remote_urls(value: str) -> str:
    # file:// indexes and find-links directories live on the host's disk, not in the build.
    return " ".join(u for u in value.split() if u.startswith(("http://", "https://")))


def build_args_from_host(settings: dict[str, str]) -> dict[str, str]:
    """Build args that make pip in the build reach the index as the host does."""
    args: dict[str, str] = {}
    if _remote_urls(settings.get("index-url", "")):
        args["PIP_INDEX_URL"] = _remote_urls(settings["index-url"])
    if _remote_urls(settings.get("extra-index-url", "")):
        args["PIP_EXTRA_INDEX_URL"] = _remote_urls(settings["extra-index-url"])
    if settings.get("trusted-host"):
        args["PIP_TRUSTED_HOST"] = settings["trusted-host"]
    if settings.get("timeout") or settings.get("default-timeout"):
        args["PIP_DEFAULT_TIMEOUT"] = settings.get("timeout") or settings["default-timeout"]
    # The local base holds the host's CA bundle (build_base.sh) at the system path; pip otherwise
    # trusts only its own certifi copy, which lacks any CA the host added (e.g. an egress proxy's).
    args["PIP_CERT"] = SYSTEM_CA_BUNDLE
    for name in ("HTTP_PROXY", "HTTPS_PROXY", "NO_PROXY", "http_proxy", "https_proxy", "no_proxy"):
        if os.environ.get(name):
            args[name] = os.environ[name]
    if settings.get("proxy"):
        args.setdefault("HTTPS_PROXY", settings["proxy"])
        args.setdefault("HTTP_PROXY", settings["proxy"])
    return args


def test_host_pip_settings_are_translated() -> None:
    # Pure logic, but it decides whether the build can reach the index at all.
    args = build_args_from_host({"index-url": "https://mirror.example/simple",
                                 "extra-index-url": "file:///opt/pypi/simple https://extra.example/simple",
                                 "trusted-host": "mirror.example", "timeout": "90"})
    assert args["PIP_INDEX_URL"] == "https://mirror.example/simple"
    assert args["PIP_EXTRA_INDEX_URL"] == "https://extra.example/simple"
    assert args["PIP_TRUSTED_HOST"] == "mirror.example" and args["PIP_DEFAULT_TIMEOUT"] == "90"
    assert args["PIP_CERT"] == SYSTEM_CA_BUNDLE
    assert "PIP_INDEX_URL" not in build_args_from_host({"index-url": "file:///opt/pypi/simple"})


# --- fixtures: engine, base image, serving image ----------------------------------------------

@pytest.fixture(scope="module")
def engine() -> None:
    assert shutil.which("docker"), "docker CLI not found (.ci/run installs docker.io)"
    info = _docker("info", "--format", "{{.ServerVersion}}", check=False, timeout=60)
    assert info.returncode == 0, f"no Docker engine: {info.stderr.strip()} (start dockerd; .ci/run does)"


@pytest.fixture(scope="module")
def base_image(engine) -> str:
    tag = os.environ.get("STEREO_RCNN_DOCKER_BASE", LOCAL_BASE)
    if _image_exists(tag):
        return tag
    assert tag == LOCAL_BASE, f"base image {tag} not found and only {LOCAL_BASE} can be built here"
    env = dict(os.environ)
    host_cert = host_pip_settings().get("cert")
    if host_cert and Path(host_cert).resolve() != Path(SYSTEM_CA_BUNDLE).resolve():
        env["EXTRA_CA"] = host_cert  # build_base.sh appends it to the image's bundle
    proc = subprocess.run(["bash", str(BUILD_BASE), tag], capture_output=True, text=True, timeout=1200, env=env)
    assert proc.returncode == 0, f"build_base.sh failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    assert _image_exists(tag)
    return tag


@pytest.fixture(scope="module")
def image(base_image) -> Iterator[str]:
    tag = f"stereo-rcnn:test-{uuid.uuid4().hex[:10]}"
    cmd = ["build", "--network", "host", "--file", str(DOCKERFILE), "--tag", tag,
           "--build-arg", f"BASE_IMAGE={base_image}"]
    for key, value in build_args_from_host(host_pip_settings()).items():
        cmd += ["--build-arg", f"{key}={value}"]
    # The classic builder: it honours --network host without BuildKit entitlements.
    env = {**os.environ, "DOCKER_BUILDKIT": "0"}
    try:
        _docker(*cmd, str(REPO), timeout=1800, env=env)
        yield tag
    finally:
        _docker("image", "rm", "--force", tag, check=False)
        # The classic builder keeps the build stage as an untagged image; it carries this label.
        _docker("image", "prune", "--force", "--filter", "label=org.stereo-rcnn.stage=build", check=False)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def running(image: str, *run_args: str, env: dict[str, str] | None = None) -> Iterator[str]:
    """Run the image's own CMD on a free port of the host network until its HEALTHCHECK says healthy.

    Yields the base URL (loopback). The container is removed afterwards; its log is shown on failure.
    """
    port = _free_port()
    env = {"STEREO_RCNN_PORT": str(port), "STEREO_RCNN_THREADS": str(THREADS), **(env or {})}
    cmd = ["run", "--detach", "--network", "host", "--health-interval", "1s"]
    for key, value in env.items():
        cmd += ["--env", f"{key}={value}"]
    cid = _docker(*cmd, *run_args, image).stdout.strip()
    try:
        deadline = time.monotonic() + HEALTHY_TIMEOUT_S
        while True:
            state = json.loads(_docker("inspect", "--format", "{{json .State}}", cid).stdout)
            health = (state.get("Health") or {}).get("Status")
            if health == "healthy":
                break
            if not state.get("Running") or health == "unhealthy" or time.monotonic() > deadline:
                out = _docker("logs", "--tail", "60", cid, check=False)
                raise AssertionError(f"container not healthy (running={state.get('Running')}, health={health}, "
                                     f"exit={state.get('ExitCode')}):\n{out.stdout[-3000:]}{out.stderr[-3000:]}"
                                     f"\nhealth log: {json.dumps((state.get('Health') or {}).get('Log', [])[-2:])}")
            time.sleep(0.5)
        yield f"http://127.0.0.1:{port}"
    except BaseException:
        out = _docker("logs", "--tail", "40", cid, check=False)
        print(f"--- container log ---\n{out.stdout}{out.stderr}", file=sys.stderr)
        raise
    finally:
        _docker("rm", "--force", "--volumes", cid, check=False)


def _in_image(image: str, code: str) -> str:
    return _docker("run", "--rm", "--network", "none", "--entrypoint", "python3", image, "-c", code).stdout


# --- the requests and the comparison -----------------------------------------------------------

def detect(client, files: dict[str, tuple[str, bytes, str]], data: dict[str, str] | None = None) -> dict:
    """POST /detect with an httpx-compatible client (httpx.Client or fastapi's TestClient)."""
    resp = client.post("/detect", files=files, data=data or {}, params={"format": "json"})
    assert resp.status_code == 200, f"{resp.status_code}: {resp.text[:500]}"
    return resp.json()


def local_answer(model_path: Path, files, data=None) -> dict:
    """The same request answered by the in-process app with the same model file."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import ServiceSettings

    app = create_app(ServiceSettings(model=model_path, threads=THREADS))
    with TestClient(app) as client:  # the with-block runs the lifespan, which loads the model in a thread
        deadline = time.monotonic() + 120
        while client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline, f"local app not ready: {client.get('/readyz').text}"
            time.sleep(0.1)
        return detect(client, files, data)


def container_answer(url: str, files, data=None) -> dict:
    import httpx

    with httpx.Client(base_url=url, timeout=120) as client:
        return detect(client, files, data)


def assert_same_objects(got: list[dict], expected: list[dict], path: str = "objects") -> None:
    """Equal structure, equal strings/ints/bools, floats equal to float32 round-off."""
    assert type(got) is type(expected), f"{path}: {type(got).__name__} vs {type(expected).__name__}"
    if isinstance(expected, dict):
        assert got.keys() == expected.keys(), f"{path}: keys {sorted(got)} vs {sorted(expected)}"
        for key in expected:
            assert_same_objects(got[key], expected[key], f"{path}.{key}")
    elif isinstance(expected, list):
        assert len(got) == len(expected), f"{path}: {len(got)} vs {len(expected)} items"
        for i, (g, e) in enumerate(zip(got, expected)):
            assert_same_objects(g, e, f"{path}[{i}]")
    elif isinstance(expected, float):
        assert math.isclose(got, expected, rel_tol=1e-5, abs_tol=1e-4), f"{path}: {got} vs {expected}"
    else:
        assert got == expected, f"{path}: {got!r} vs {expected!r}"


# --- the tests ---------------------------------------------------------------------------------

def test_image_is_small_rootless_torch_free(image: str) -> None:
    cfg = json.loads(_docker("image", "inspect", "--format", "{{json .}}", image).stdout)
    size = int(cfg["Size"])
    print(f"image {image}: {size / 1e6:.1f} MB")
    assert size < SIZE_LIMIT_BYTES, f"image is {size / 1e6:.0f} MB (goal < {SIZE_LIMIT_BYTES / 1e6:.0f} MB)"
    config = cfg["Config"]
    assert config["Cmd"] == ["stereo-rcnn", "serve", "--host", "0.0.0.0"]
    assert config["Healthcheck"]["Test"][0] == "CMD" and "healthcheck.py" in config["Healthcheck"]["Test"][-1]
    facts = json.loads(_in_image(image, (
        "import importlib.util, json, os, shutil;"
        "print(json.dumps({'uid': os.getuid(), 'torch': importlib.util.find_spec('torch') is not None,"
        " 'ort': importlib.util.find_spec('onnxruntime') is not None, 'cli': shutil.which('stereo-rcnn')}))")))
    assert facts["uid"] != 0 and facts["torch"] is False and facts["ort"] is True, facts
    assert facts["cli"] == "/opt/venv/bin/stereo-rcnn", facts


def test_baked_in_default_model_answers_like_the_local_service(image: str) -> None:
    from service.settings import default_model_path, demo_dir

    model, demo = default_model_path(), demo_dir()
    needed = [model, demo / "left.png", demo / "right.png", demo / "calib.txt"]
    missing = [str(p.relative_to(REPO)) for p in needed if not p.is_file()]
    assert not missing, f"not committed yet: {missing} (the image must serve the packaged default model)"
    files = {name: (f"{name}.png", (demo / f"{name}.png").read_bytes(), "image/png") for name in ("left", "right")}
    files["calib"] = ("calib.txt", (demo / "calib.txt").read_bytes(), "text/plain")
    # The image serves its packaged copy of the model: the same bytes as the repository's file.
    inside = _in_image(image, "import hashlib, service.settings as s;"
                              "print(hashlib.sha256(s.default_model_path().read_bytes()).hexdigest())").strip()
    assert inside == __import__("hashlib").sha256(model.read_bytes()).hexdigest()

    with running(image) as url:
        got = container_answer(url, files)
    expected = local_answer(model, files)
    assert got["model"] == expected["model"] and got["image"] == expected["image"]
    assert expected["objects"], "the default model finds nothing on the demo pair: nothing to compare"
    assert_same_objects(got["objects"], expected["objects"])


def test_mounted_model_selected_by_env_is_served(image: str, tmp_path: Path) -> None:
    import cv2

    from geometry.calib import RectifiedStereo

    from tests.support import contract_model as contract

    models = tmp_path / "models"
    models.mkdir()
    model = contract.build_contract_model(models / "mine.onnx", name="mounted-contract", version="9.9.9")
    models.chmod(0o755)
    model.chmod(0o644)  # readable to the image's non-root uid
    fx, fy, cx, cy, baseline = 721.5, 721.5, 320.0, 96.0, 0.54
    stereo = RectifiedStereo.from_intrinsics(fx, fy, cx, cy, baseline)
    left, right, drawn = contract.render_pair(stereo, [{"colour": 0, "x": -2.0, "z": 14.0},
                                                       {"colour": 2, "x": 3.0, "z": 24.0}], seed=3)
    files = {}
    for name, rgb in (("left", left), ("right", right)):
        ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        assert ok
        files[name] = (f"{name}.png", png.tobytes(), "image/png")
    data = {"fx": str(fx), "fy": str(fy), "cx": str(cx), "cy": str(cy), "baseline": str(baseline)}

    with running(image, "--volume", f"{models}:/models:ro", env={"STEREO_RCNN_MODEL": "/models/mine.onnx"}) as url:
        got = container_answer(url, files, data)
    expected = local_answer(model, files, data)
    assert got["model"]["name"] == "mounted-contract" and got["model"]["version"] == "9.9.9", got["model"]
    assert len(expected["objects"]) == len(drawn) == 2, expected["objects"]
    assert_same_objects(got["objects"], expected["objects"])
    # And the answer is about this scene: the drawn boxes come back (the contract model is exact).
    got_boxes = sorted(o["box_left"] for o in got["objects"])
    np.testing.assert_allclose(got_boxes, sorted(d["box_left"] for d in drawn), atol=2.0)
