"""Inference backends (service/inference/backends): the same ONNX file, the same outputs, on each runtime.

Run on the packaged lite model and the demo pair (a real network), and on the contract graph for
the error paths. openvino is a dev dependency, so its backend is tested here, not skipped.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import threading
from pathlib import Path

import numpy as np
import onnx
import pytest
from tests.support.service import detect_files, wait_ready
from fastapi.testclient import TestClient

from geometry.calib import read_calib
from service.app import create_app, load_detector
from service.inference.backends import BACKENDS, BackendOptions, ModelError, load_backend
from service.inference.backends.onnx_meta import parse_metadata
from service.inference.backends.onnxruntime import QUANT_KEY, int8_sibling
from stereo_rcnn.commands.serve import settings_from_args
from service.inference.detector import Detector
from service.request.images import decode_pair, read_header
from service.settings import ServiceSettings, default_model_path, demo_dir
from stereo_rcnn.cli import main


@pytest.fixture(scope="module")
def demo_rgb() -> tuple[np.ndarray, np.ndarray]:
    left, right = ((demo_dir() / n).read_bytes() for n in ("left.png", "right.png"))
    return decode_pair(left, read_header(left, "left"), right, read_header(right, "right"))


@pytest.fixture(scope="module")
def reference(demo_rgb):
    det = Detector(default_model_path(), intra_op_threads=1)
    policy = demo_policy(det)
    inputs = policy.to_tensor(demo_rgb[0]), policy.to_tensor(demo_rgb[1])
    return inputs, det.run_network(*inputs)


def demo_policy(det: Detector):
    """The input policy for the demo pair's camera (the packaged model scales by focal length)."""
    return det.info.input_policy.for_camera(read_calib(demo_dir() / "calib.txt").stereo.fx)


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 4) x (M, 4) -> (N, M) IoU of x1, y1, x2, y2 boxes."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area = lambda x: np.prod(x[:, 2:] - x[:, :2], axis=1)  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None, :] - inter)


def test_metadata_reader_matches_onnx() -> None:
    path = default_model_path()
    assert parse_metadata(path.read_bytes()) == {p.key: p.value for p in onnx.load(str(path)).metadata_props}


def test_not_an_onnx_file_is_a_model_error(tmp_path) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\xff\xff\xff\xff not protobuf")
    with pytest.raises(ModelError, match="not an ONNX model"):
        Detector(bad)


def test_openvino_fp32_gives_the_reference_outputs(reference) -> None:
    inputs, ref = reference
    det = Detector(default_model_path(), intra_op_threads=1, backend="openvino-fp32")
    assert det.info.backend.precision == "fp32" and det.info.backend.runtime.startswith("openvino")
    out = det.run_network(*inputs)
    assert len(out) == len(ref) > 0
    np.testing.assert_allclose(out.boxes_left, ref.boxes_left, atol=0.05)
    np.testing.assert_allclose(out.boxes_right, ref.boxes_right, atol=0.05)
    np.testing.assert_allclose(out.scores, ref.scores, atol=1e-3)
    np.testing.assert_array_equal(out.labels, ref.labels)


def test_openvino_compiles_each_input_shape_once(reference, demo_rgb) -> None:
    """A shape seen first gets its own fixed-shape compile, kept for later requests of that shape and
    giving the dynamic compile's outputs (fp32); a new shape over the cap runs on the dynamic compile."""
    inputs, _ = reference
    det = Detector(default_model_path(), intra_op_threads=1, backend="openvino-fp32", static_shapes=1)
    assert det.info.backend.details["static_shapes"] == 1
    backend = det.backend
    feeds = {"left": inputs[0], "right": inputs[1]}
    dynamic = backend._dynamic.run(feeds, list(det.output_names))
    out = det.run_network(*inputs)
    assert len(backend._static) == 1
    static = next(iter(backend._static.values()))
    assert static is not backend._dynamic and backend._network_for(feeds) is static
    assert [i.get_partial_shape().is_static for i in static.compiled.inputs] == [True, True]
    by_name = dict(zip(det.output_names, dynamic))
    assert len(out) == len(by_name["scores"]) > 0
    np.testing.assert_allclose(out.boxes_left, by_name["boxes_left"], atol=0.01)
    np.testing.assert_allclose(out.scores, by_name["scores"], atol=1e-4)
    policy = demo_policy(det)
    smaller = [policy.to_tensor(np.ascontiguousarray(img[:, :900])) for img in demo_rgb]
    assert smaller[0].shape != inputs[0].shape
    assert backend._network_for({"left": smaller[0], "right": smaller[1]}) is backend._dynamic
    det.run_network(*smaller)
    assert len(backend._static) == 1 and backend._network_for(feeds) is static


def test_openvino_default_keeps_the_confident_objects(reference) -> None:
    """bf16 where the CPU has it: every confident reference object (score >= 0.5) found again with
    its label. bf16 moves boxes: on this model one demo box lands at IoU 0.70 (the IoU >= 0.9
    criterion was a benchmark row, not a promise; the accuracy gate is `stereo-rcnn gate-backends`)."""
    import openvino as ov

    inputs, ref = reference
    det = Detector(default_model_path(), intra_op_threads=1, backend="openvino")
    bf16 = "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")
    assert det.info.backend.precision == ("bf16" if bf16 else "fp32")
    out = det.run_network(*inputs)
    keep = ref.scores >= 0.5
    assert keep.any()
    overlap = iou(ref.boxes_left[keep], out.boxes_left)
    best = overlap.argmax(axis=1)
    assert (overlap.max(axis=1) >= 0.5).all()
    np.testing.assert_array_equal(out.labels[best], ref.labels[keep])
    assert np.median(overlap.max(axis=1)) >= 0.9


def test_openvino_mixed_keeps_the_reference_boxes(reference) -> None:
    """bf16 body, fp32 heads (the graph split at the RoI pooling): the confident objects come back
    where fp32 put them (whole-network bf16 moved one of the 1.0.0 model's by 6.6 px)."""
    import openvino as ov

    inputs, ref = reference
    det = Detector(default_model_path(), intra_op_threads=1, backend="openvino-mixed")
    bf16 = "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")
    assert det.info.backend.precision == ("bf16+fp32" if bf16 else "fp32")
    out = det.run_network(*inputs)
    keep = ref.scores >= 0.5
    overlap = iou(ref.boxes_left[keep], out.boxes_left)
    best = overlap.argmax(axis=1)
    # every confident object comes back at IoU >= 0.85 (the shipped model 2.0.0: four of five at
    # >= 0.997, one at 0.872); the ones at >= 0.9 within 1 px
    assert keep.sum() >= 3 and (overlap.max(axis=1) >= 0.85).all()
    close = overlap.max(axis=1) >= 0.9
    assert close.mean() >= 0.75
    np.testing.assert_array_equal(out.labels[best], ref.labels[keep])
    np.testing.assert_allclose(out.boxes_left[best][close], ref.boxes_left[keep][close], atol=1.0)
    np.testing.assert_allclose(out.dimensions[best][close], ref.dimensions[keep][close], atol=0.05)


def test_v1_model_reports_backend_and_precision() -> None:
    with TestClient(create_app(ServiceSettings(model=default_model_path(), backend="openvino-fp32",
                                               threads=1))) as c:
        wait_ready(c, timeout_s=300)
        doc = c.get("/v1/model").json()
    assert doc["backend"]["name"] == "openvino-fp32" and doc["precision"] == "fp32"
    assert doc["backend"]["file"] == default_model_path().name
    assert doc["sha256"] == hashlib.sha256(default_model_path().read_bytes()).hexdigest()


def test_backend_setting_from_env_and_cli(monkeypatch) -> None:
    monkeypatch.setenv("STEREO_RCNN_BACKEND", "openvino")
    assert ServiceSettings().backend == "openvino"
    with pytest.raises(ValueError, match="unknown backend"):
        ServiceSettings(backend="tensorrt")

    class Args:
        backend = "onnxruntime-int8"

    assert settings_from_args(Args()).backend == "onnxruntime-int8"
    assert set(BACKENDS) == {"onnxruntime", "onnxruntime-int8", "openvino", "openvino-mixed", "openvino-fp32", "auto"}


def test_unknown_backend_on_the_command_line_exits_2(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["serve", "--backend", "tensorrt"])
    assert exc.value.code == 2
    d = demo_dir()
    rc = main(["predict", "--checkpoint", "x.pt", "--backend", "openvino", "--data", str(d), "--out", "x"])
    assert rc == 2 and "--backend applies to --model" in capsys.readouterr().err


def test_int8_backend_needs_its_own_int8_graph(tmp_path, contract_model) -> None:
    model = tmp_path / "m.onnx"
    shutil.copy(contract_model, model)
    with pytest.raises(ModelError, match=r"m\.int8\.onnx does not exist"):
        Detector(model, backend="onnxruntime-int8")
    # a sibling made from another float32 file is refused, not served with the old weights
    proto = onnx.load(str(model))
    proto.metadata_props.add(key=QUANT_KEY, value=json.dumps({"scheme": "test", "source_sha256": "0" * 64}))
    onnx.save(proto, str(int8_sibling(model)))
    with pytest.raises(ModelError, match="made from another model"):
        Detector(model, backend="onnxruntime-int8")
    proto.metadata_props[-1].value = json.dumps(
        {"scheme": "test", "source_sha256": hashlib.sha256(model.read_bytes()).hexdigest()})
    onnx.save(proto, str(int8_sibling(model)))
    det = Detector(model, backend="onnxruntime-int8")
    assert det.info.backend.precision == "int8" and det.info.backend.file == str(int8_sibling(model))
    assert det.info.sha256 == hashlib.sha256(model.read_bytes()).hexdigest()  # the model, not the file run


def test_openvino_missing_is_a_clear_error(monkeypatch, contract_model) -> None:
    import builtins

    real_import = builtins.__import__

    def no_openvino(name, *args, **kwargs):
        if name == "openvino" or name.startswith("openvino."):
            raise ImportError("No module named 'openvino'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_openvino)
    data = Path(contract_model).read_bytes()
    with pytest.raises(ModelError, match=r"pip install 'stereo-rcnn\[openvino\]'"):
        load_backend("openvino", Path(contract_model), data, parse_metadata(data), BackendOptions())


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino", "openvino-mixed"])
def test_two_inferences_at_once_on_one_real_session(backend) -> None:
    """max_concurrent=2: two /detect requests run on one session at the same time and both get the
    result a lone request gets."""
    d = demo_dir()
    files = detect_files((d / "left.png").read_bytes(), (d / "right.png").read_bytes(),
                         (d / "calib.txt").read_text())
    peak = {"now": 0, "max": 0}
    lock = threading.Lock()

    def instrumented(settings):
        det = load_detector(settings)
        run = det.backend.run

        def counting_run(feeds, outputs):
            with lock:
                peak["now"] += 1
                peak["max"] = max(peak["max"], peak["now"])
            try:
                return run(feeds, outputs)
            finally:
                with lock:
                    peak["now"] -= 1

        det.backend.run = counting_run
        return det

    app = create_app(ServiceSettings(model=default_model_path(), backend=backend, threads=1, max_concurrent=2),
                     detector_factory=instrumented)
    with TestClient(app) as c:
        wait_ready(c, timeout_s=300)  # OpenVINO compiles for seconds, far longer on a loaded machine
        alone = c.post("/detect", files=files)
        assert alone.status_code == 200, alone.text
        barrier = threading.Barrier(2)
        results: list = [None, None]

        def post(i: int) -> None:
            barrier.wait()
            results[i] = c.post("/detect", files=files)

        threads = [threading.Thread(target=post, args=(i,)) for i in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
    for r in results:
        assert r is not None and r.status_code == 200, r
        assert r.json()["objects"] == alone.json()["objects"]
    assert alone.json()["objects"]
    assert peak["max"] == 2  # both networks were running at the same moment on the one session
