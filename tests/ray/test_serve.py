"""``stereo-rcnn ray-serve`` on a real local Ray cluster: 2 replicas behind Ray Serve's HTTP proxy.

One cluster for the module (it takes ~10-30 s to start here); the tests run in file order and the
last one stops it with SIGTERM. Requests go to 127.0.0.1 only, a few at a time.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from tests.support.processes import alive, cli_env, descendants, start_cli, stop_group, wait_for_line
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import ServiceSettings, default_model_path, demo_dir

pytestmark = pytest.mark.ray

REPLICA = "ray::ServeReplica:stereo-rcnn:"
# per replica: 1 inference running + 1 waiting, then the app's own 503 (as the single-process server)
SETTINGS = ["--threads", "1", "--max-concurrent", "1", "--max-queue", "1", "--max-pixels", "9000000"]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def demo() -> dict:
    d = demo_dir()
    return {"left": ("left.png", (d / "left.png").read_bytes(), "image/png"),
            "right": ("right.png", (d / "right.png").read_bytes(), "image/png"),
            "calib": ("calib.txt", (d / "calib.txt").read_bytes(), "text/plain")}


@pytest.fixture(scope="module")
def reference_objects(demo) -> list:
    """The single-process server's answer to the demo pair (same model, same thread count)."""
    settings = ServiceSettings(model=default_model_path(), threads=1)
    with TestClient(create_app(settings)) as client:
        deadline = time.monotonic() + 120
        while client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline, "reference app not ready"
            time.sleep(0.05)
        res = client.post("/detect", files=demo)
        assert res.status_code == 200, res.text
        objects = res.json()["objects"]
    assert objects, "the demo pair must give objects, or the comparison proves nothing"
    return objects


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    port = _free_port()
    log = tmp_path_factory.mktemp("ray_serve") / "ray-serve.log"
    proc = start_cli(["ray-serve", "--replicas", "2", "--host", "127.0.0.1", "--port", str(port), *SETTINGS], log)
    try:
        wait_for_line(proc, log, "ray-serve: 2 replica(s)", timeout_s=240)
        yield {"proc": proc, "url": f"http://127.0.0.1:{port}", "log": log}
    finally:
        stop_group(proc)


def _replicas(proc) -> list[int]:
    return sorted(p for p, cmd in descendants(proc.pid).items() if cmd.startswith(REPLICA))


def _post(url: str, demo: dict) -> httpx.Response:
    with httpx.Client(timeout=120) as client:
        return client.post(url + "/detect", files=demo)


def test_routes_and_errors_are_the_apps(cluster) -> None:
    # OpenCV's decoder limits reach the replica processes (they read them at import)
    for pid in _replicas(cluster["proc"]):
        environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        assert b"OPENCV_IO_MAX_IMAGE_PIXELS=9000000" in environ
    url = cluster["url"]
    assert httpx.get(url + "/healthz", timeout=30).status_code == 200
    ready = httpx.get(url + "/readyz", timeout=30)
    assert ready.status_code == 200 and ready.json()["status"] == "ready"
    assert httpx.get(url + "/v1/model", timeout=30).json()["preset"] == "lite"
    assert "stereo_rcnn_requests" in httpx.get(url + "/metrics", timeout=30).text
    bad = httpx.post(url + "/detect", content=b"x", headers={"content-type": "text/plain"}, timeout=30)
    assert bad.status_code == 415 and bad.json()["error"]["code"] == "unsupported_media_type"


def test_concurrent_requests_get_200_or_503_and_the_same_objects(cluster, demo, reference_objects) -> None:
    assert len(_replicas(cluster["proc"])) == 2
    # 10 at once against 2 replicas x (1 running + 1 queued): some must be refused, none may queue on
    with ThreadPoolExecutor(10) as pool:
        responses = list(pool.map(lambda _: _post(cluster["url"], demo), range(10)))
    codes = [r.status_code for r in responses]
    assert set(codes) <= {200, 503}, codes
    assert codes.count(200) >= 2 and codes.count(503) >= 1, codes
    for r in responses:
        if r.status_code == 200:
            assert r.json()["objects"] == reference_objects
        else:
            assert int(r.headers["retry-after"]) >= 0
            assert r.json()["error"]["code"] == "saturated"


def test_a_killed_replica_is_replaced_under_load(cluster, demo) -> None:
    proc = cluster["proc"]
    before = _replicas(proc)
    assert len(before) == 2
    results: list[tuple[float, int]] = []
    stop = threading.Event()

    def load() -> None:
        while not stop.is_set():
            try:
                code = _post(cluster["url"], demo).status_code
            except httpx.HTTPError:
                code = -1
            results.append((time.monotonic(), code))

    threads = [threading.Thread(target=load) for _ in range(2)]
    for t in threads:
        t.start()
    try:
        time.sleep(2.0)
        killed_at = time.monotonic()
        import os

        os.kill(before[0], signal.SIGKILL)
        deadline = killed_at + 120
        while True:
            now = _replicas(proc)
            if len(now) == 2 and before[0] not in now:
                break
            assert time.monotonic() < deadline, f"replica {before[0]} not replaced: {now}"
            time.sleep(0.5)
        replaced_at = time.monotonic()
        # the load goes on until a few requests have been answered after the replacement
        while sum(1 for t, c in results if t > replaced_at and c == 200) < 3:
            assert time.monotonic() < replaced_at + 60, results
            time.sleep(0.2)
    finally:
        stop.set()
        for t in threads:
            t.join(150)
    after_kill = [c for t, c in results if t > killed_at]
    # only the requests that were inside the killed replica may fail (one per load thread at most)
    failed = [c for c in after_kill if c not in (200, 503)]
    assert len(failed) <= len(threads), results
    assert after_kill.count(200) >= 3, results


def test_sigterm_shuts_everything_down_within_10_s(cluster) -> None:
    proc = cluster["proc"]
    ray_processes = descendants(proc.pid)
    assert any("raylet" in cmd for cmd in ray_processes.values()), ray_processes
    assert len(_replicas(proc)) == 2
    proc.send_signal(signal.SIGTERM)
    sent = time.monotonic()
    assert proc.wait(10) == 0, Path(cluster["log"]).read_text()[-3000:]
    while alive(ray_processes) and time.monotonic() < sent + 10:
        time.sleep(0.2)
    left = {p: ray_processes[p] for p in alive(ray_processes)}
    assert not left, f"Ray processes left 10 s after SIGTERM: {left}"
    with pytest.raises(httpx.ConnectError):
        httpx.get(cluster["url"] + "/healthz", timeout=5)


def test_sigterm_leaves_a_joined_cluster_running(tmp_path) -> None:
    """With --address the command deploys into someone else's cluster: on SIGTERM it removes its
    application and leaves the cluster (its GCS and raylet) as it found it."""
    ray_cli = [sys.executable, "-m", "ray.scripts.scripts"]
    gcs_port, http_port = _free_port(), _free_port()
    env = cli_env()
    subprocess.run([*ray_cli, "start", "--head", "--port", str(gcs_port), "--num-cpus", "2",
                    "--include-dashboard=false", "--disable-usage-stats"], env=env, check=True, timeout=180,
                   capture_output=True)
    try:
        before = {p: cmd for p, cmd in _proc_cmds().items() if "raylet" in cmd or "gcs_server" in cmd}
        assert before, "ray start left no raylet"
        log = tmp_path / "joined.log"
        proc = start_cli(["ray-serve", "--address", f"127.0.0.1:{gcs_port}", "--replicas", "1", "--host", "127.0.0.1",
                          "--port", str(http_port), *SETTINGS], log)
        try:
            wait_for_line(proc, log, "ray-serve: 1 replica(s)", timeout_s=240)
            assert httpx.get(f"http://127.0.0.1:{http_port}/healthz", timeout=30).status_code == 200
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(10) == 0, log.read_text()[-3000:]
        finally:
            stop_group(proc)
        assert sorted(alive(before)) == sorted(before), "the joined cluster's GCS or raylet stopped"
        status = subprocess.run([*ray_cli, "status", "--address", f"127.0.0.1:{gcs_port}"], env=env,
                                capture_output=True, text=True, timeout=60)
        assert status.returncode == 0, status.stderr[-2000:]
    finally:
        subprocess.run([*ray_cli, "stop", "--force"], env=env, timeout=120, capture_output=True)


def _proc_cmds() -> dict[int, str]:
    return descendants(1)
