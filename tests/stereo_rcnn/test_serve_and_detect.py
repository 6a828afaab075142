"""`stereo-rcnn serve` (a real process), `detect` (local and --url), `--visualize`, `predict --model`."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from tests.support.service import detect_files, encode_png, free_port, live_server, wait_ready

from geometry.kitti.labels import read_labels
from service.app import create_app
from service.server import uvicorn_kwargs
from stereo_rcnn.commands.serve import settings_from_args
from service.settings import ServiceSettings
from stereo_rcnn.cli import build_parser, main
from tests.support import REPO

CLI = Path(sys.executable).parent / "stereo-rcnn"


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory, scene) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("pair")
    paths = {"left": d / "left.png", "right": d / "right.png", "calib": d / "calib.txt"}
    paths["left"].write_bytes(scene["left_png"])
    paths["right"].write_bytes(scene["right_png"])
    paths["calib"].write_text(scene["calib"])
    return paths


def _serve(args: list[str]) -> subprocess.Popen:
    cmd = [str(CLI)] if CLI.exists() else [sys.executable, "-m", "stereo_rcnn"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([*cmd, "serve", *args], cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True)


def _stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)  # its own session: the uvicorn workers go too
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    return proc.stdout.read().decode(errors="replace") if proc.stdout else ""


def _wait_ready(url: str, proc: subprocess.Popen, timeout_s: float = 90.0) -> None:
    deadline = time.monotonic() + timeout_s
    with httpx.Client(base_url=url, timeout=5) as c:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise AssertionError(f"serve exited with {proc.returncode}: {_stop(proc)}")
            try:
                if c.get("/readyz").status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
    raise AssertionError(f"serve did not become ready: {_stop(proc)}")


@pytest.mark.parametrize("workers", [1, 2])
def test_serve_process(contract_model, scene, client, workers) -> None:
    """The real console script on 127.0.0.1: /readyz then /detect, same objects as in-process."""
    port = free_port()
    proc = _serve(["--model", str(contract_model), "--host", "127.0.0.1", "--port", str(port), "--threads", "1",
                   "--workers", str(workers), "--log-level", "warning"])
    url = f"http://127.0.0.1:{port}"
    try:
        _wait_ready(url, proc)
        files = detect_files(scene["left_png"], scene["right_png"], scene["calib"])
        with httpx.Client(base_url=url, timeout=60) as c:
            for _ in range(100):  # with 2 workers, the other one may still be loading its session
                resp = c.post("/detect", files=files)
                if resp.status_code != 503 or resp.json()["error"]["code"] != "model_not_ready":
                    break
                time.sleep(0.1)
            assert resp.status_code == 200, resp.text
            bad = c.post("/detect", files=detect_files(b"garbage", scene["right_png"], scene["calib"]))
            assert bad.status_code == 400 and bad.json()["error"]["field"] == "left"
            assert c.get("/healthz").status_code == 200
        expected = client.post("/detect", files=files).json()["objects"]
        assert resp.json()["objects"] == expected
    finally:
        _stop(proc)
    assert proc.returncode is not None


def test_json_logs_are_json_lines_even_for_what_uvicorn_logs(contract_model) -> None:
    """With --log-format json every line the server writes parses, uvicorn's own (startup, invalid
    HTTP requests, a request id with control characters in it) included."""
    import socket

    port = free_port()
    proc = _serve(["--model", str(contract_model), "--port", str(port), "--log-format", "json"])
    try:
        url = f"http://127.0.0.1:{port}"
        _wait_ready(url, proc)
        for junk in (b"GARBAGE\r\n\r\n", b"GET / HTTP/1.1\r\nHost: x\r\nBad Header\r\n\r\n"):
            with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
                sock.sendall(junk)
                assert sock.recv(64).startswith(b"HTTP/1.1 400")
        odd = httpx.get(url + "/healthz", headers={"x-request-id": b'x"}{\xe9 \\n'}, timeout=10)
        assert odd.status_code == 200 and odd.headers["x-request-id"] != 'x"}{\xe9 \\n'  # replaced, not echoed
        broken = httpx.post(url + "/detect", content=b"no parts here" * 40,
                            headers={"content-type": "multipart/form-data; boundary=zz"}, timeout=10)
        assert broken.status_code == 400  # python-multipart logs a warning of its own on the way
        control = httpx.get(url + "/healthz", headers={"x-request-id": b"a\x1b[31m"}, timeout=10)
        assert control.status_code == 400 and control.json()["error"]["code"] == "bad_request"
    finally:
        out = _stop(proc)
    lines = [line for line in out.splitlines() if line.strip()]
    assert lines and all(isinstance(json.loads(line), dict) for line in lines), out[-2000:]


def test_serve_refuses_a_missing_model(tmp_path, capsys) -> None:
    assert main(["serve", "--model", str(tmp_path / "nope.onnx"), "--port", "1"]) == 2
    assert "model file not found" in capsys.readouterr().err


def test_serve_options_become_settings_and_worker_env(monkeypatch, contract_model) -> None:
    parser = build_parser(["serve"])
    args = parser.parse_args(["serve", "--model", str(contract_model), "--port", "9123", "--workers", "3",
                              "--threads", "1", "--max-concurrent", "2", "--max-upload-bytes", "1000"])
    settings = settings_from_args(args)
    assert (settings.port, settings.workers, settings.threads, settings.max_concurrent) == (9123, 3, 1, 2)
    for key in settings.to_env():  # let monkeypatch restore whatever uvicorn_kwargs exports
        monkeypatch.setenv(key, "")
    app, kwargs = uvicorn_kwargs(settings)
    assert app == "service.app:create_app_from_env"
    assert kwargs["factory"] is True and kwargs["workers"] == 3 and kwargs["port"] == 9123
    assert os.environ["STEREO_RCNN_MAX_UPLOAD_BYTES"] == "1000"
    assert ServiceSettings() == settings  # what each worker process rebuilds
    assert not settings.test_time_flip
    flip = settings_from_args(parser.parse_args(["serve", "--model", str(contract_model), "--test-time-flip"]))
    assert flip.test_time_flip and flip.to_env()["STEREO_RCNN_TEST_TIME_FLIP"] in ("True", "true", "1")
    bad = parser.parse_args(["serve", "--threads", "0"])
    with pytest.raises(ValueError, match="--threads"):
        settings_from_args(bad)
    strict = settings_from_args(parser.parse_args(["serve", "--min-score-3d", "0.5", "--score-threshold", "0.2"]))
    assert (strict.min_score_3d, strict.score_threshold) == (0.5, 0.2)
    assert strict.to_env()["STEREO_RCNN_MIN_SCORE_3D"] == "0.5"
    with pytest.raises(ValueError, match="--min-score-3d"):
        settings_from_args(parser.parse_args(["serve", "--min-score-3d", "1.5"]))


def test_detect_local_and_url_give_the_same_objects(contract_model, pair_files, tmp_path) -> None:
    local_out, url_out = tmp_path / "local.json", tmp_path / "url.json"
    base = ["detect", "--left", str(pair_files["left"]), "--right", str(pair_files["right"]),
            "--calib", str(pair_files["calib"])]
    assert main([*base, "--model", str(contract_model), "--threads", "1", "-o", str(local_out)]) == 0
    app = create_app(ServiceSettings(model=contract_model))
    with live_server(app) as url:
        with httpx.Client(base_url=url) as c:
            wait_ready(c)
        assert main([*base, "--url", url, "-o", str(url_out)]) == 0
        kitti_url = tmp_path / "url.txt"
        assert main([*base, "--url", url, "--format", "kitti", "--no-align", "-o", str(kitti_url)]) == 0
    local, remote = json.loads(local_out.read_text()), json.loads(url_out.read_text())
    assert len(local["objects"]) == 2
    assert local["objects"] == remote["objects"]
    assert local["image"] == remote["image"] and local["model"] == remote["model"]
    kitti_local = tmp_path / "local.txt"
    assert main([*base, "--model", str(contract_model), "--format", "kitti", "--no-align", "-o",
                 str(kitti_local)]) == 0
    assert kitti_local.read_text() == kitti_url.read_text()
    assert len(read_labels(kitti_local)) == 2


def test_detect_url_reports_server_errors(contract_model, pair_files, tmp_path, capsys) -> None:
    bad_left = tmp_path / "bad.png"
    bad_left.write_bytes(b"not a png")
    app = create_app(ServiceSettings(model=contract_model))
    with live_server(app) as url:
        with httpx.Client(base_url=url) as c:
            wait_ready(c)
        code = main(["detect", "--left", str(bad_left), "--right", str(pair_files["right"]),
                     "--calib", str(pair_files["calib"]), "--url", url])
    assert code == 2
    assert "400" in capsys.readouterr().err


def test_detect_bad_input_exits_2(contract_model, pair_files, tmp_path, capsys) -> None:
    bad_calib = tmp_path / "calib.txt"
    bad_calib.write_text("P2: 1 2 3\n")
    args = ["detect", "--left", str(pair_files["left"]), "--right", str(pair_files["right"]),
            "--model", str(contract_model)]
    assert main([*args, "--calib", str(bad_calib)]) == 2
    assert main(["detect", "--left", str(tmp_path / "none.png"), "--right", str(pair_files["right"]),
                 "--calib", str(pair_files["calib"]), "--model", str(contract_model)]) == 2
    err = capsys.readouterr().err
    assert "P2" in err and "none.png" in err
    # test-time flip is a property of whoever runs the network: not of a request to a server
    assert main(["detect", "--left", str(pair_files["left"]), "--right", str(pair_files["right"]),
                 "--calib", str(pair_files["calib"]), "--url", "http://127.0.0.1:9", "--test-time-flip"]) == 2
    assert main(["predict", "--checkpoint", str(tmp_path / "x.pt"), "--data", str(tmp_path), "--out",
                 str(tmp_path / "p"), "--test-time-flip"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all("--test-time-flip" in line for line in err), err


def test_visualize_draws_boxes_and_birds_eye(contract_model, pair_files, scene, tmp_path) -> None:
    out = tmp_path / "vis.png"
    assert main(["detect", "--left", str(pair_files["left"]), "--right", str(pair_files["right"]),
                 "--calib", str(pair_files["calib"]), "--model", str(contract_model), "--visualize", str(out),
                 "-o", str(tmp_path / "r.json")]) == 0
    img = cv2.imread(str(out))
    h, w = scene["left"].shape[:2]
    assert img.shape == (h, w + h, 3)
    left_bgr = scene["left"][:, :, ::-1]
    changed = np.any(img[:, :w] != left_bgr, axis=2)
    doc = json.loads((tmp_path / "r.json").read_text())
    for obj in doc["objects"]:  # drawing happens around each object's box, not elsewhere
        x1, y1, x2, y2 = (int(round(v)) for v in obj["box_left"])
        assert changed[max(y1 - 15, 0):y2 + 15, max(x1 - 15, 0):x2 + 15].sum() > 50
    assert not changed[:, :40].any()  # nothing drawn far from the objects (the scene's left margin)
    bev = img[:, w:]
    assert (np.abs(bev.astype(int) - 32).sum(axis=2) > 60).sum() > 20  # footprints drawn on the top view


def test_predict_writes_kitti_and_json_as_served(contract_model, scene, client, tmp_path) -> None:
    data = tmp_path / "kitti"
    for sub in ("image_2", "image_3", "calib"):
        (data / "training" / sub).mkdir(parents=True)
    (data / "ImageSets").mkdir()
    black = encode_png(np.zeros_like(scene["left"]))
    frames = {"000000": (scene["left_png"], scene["right_png"]), "000001": (black, black)}
    for fid, (lb, rb) in frames.items():
        (data / "training" / "image_2" / f"{fid}.png").write_bytes(lb)
        (data / "training" / "image_3" / f"{fid}.png").write_bytes(rb)
        (data / "training" / "calib" / f"{fid}.txt").write_text(scene["calib"])
    (data / "ImageSets" / "val.txt").write_text("000000\n000001\n")
    out = tmp_path / "pred"
    assert main(["predict", "--model", str(contract_model), "--data", str(data), "--split", "val",
                 "--out", str(out)]) == 0
    served = client.post("/detect", params={"format": "kitti"},
                         files=detect_files(scene["left_png"], scene["right_png"], scene["calib"]))
    assert (out / "000000.txt").read_text() == served.text
    assert len((out / "000000.txt").read_text().splitlines()) == 2
    assert (out / "000001.txt").read_text() == ""  # a frame with nothing still gets its file
    doc = json.loads((out / "000000.json").read_text())
    served_doc = client.post("/detect", files=detect_files(scene["left_png"], scene["right_png"],
                                                           scene["calib"])).json()
    assert doc["frame_id"] == "000000" and doc["objects"] == served_doc["objects"]
    assert json.loads((out / "000001.json").read_text())["objects"] == []
    # --no-align, and a bad folder is a one-line error
    assert main(["predict", "--model", str(contract_model), "--data", str(data), "--out", str(tmp_path / "p2"),
                 "--no-align", "--limit", "1"]) == 0
    assert not json.loads((tmp_path / "p2" / "000000.json").read_text())["objects"][0]["aligned"]
    assert main(["predict", "--model", str(contract_model), "--data", str(tmp_path / "nowhere"),
                 "--out", str(tmp_path / "p3")]) == 2
