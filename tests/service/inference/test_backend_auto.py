"""`--backend auto`: which backends are candidates (the recorded accuracy gate, BF16), the choice by
measured network time, what /v1/model says of it; `stereo-rcnn gate-backends` records the gate."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

import service
from geometry.synth.dataset import generate_dataset
from service.inference.backends import ModelError
from service.inference.backends.auto import (GATE_META_KEY, MIN_GAIN, REFERENCE, candidates, gate_results,
                                             select_backend)
from service.inference.backends.base import BackendInfo, BackendUnavailable
from service.inference.backends.onnx_meta import parse_metadata, with_metadata
from service.inference.detector import Detector
from stereo_rcnn.cli import main

MODEL = Path(service.__file__).parent / "models" / "default.onnx"


def gate_meta(**passed: bool) -> dict[str, str]:
    return {GATE_META_KEY: json.dumps({"backends": {name.replace("_", "-"): {"passed": ok, "worst_drop": 0.1 if ok else 2.0}
                                                    for name, ok in passed.items()}})}


class FakeBackend:
    """A backend whose network takes ``ms`` milliseconds."""

    def __init__(self, name: str, ms: float) -> None:
        self.ms, self.output_names = ms, ["scores"]
        self.info = BackendInfo(name, "fp32", "fake 0", "m.onnx")

    def run(self, feeds, outputs):
        time.sleep(self.ms / 1e3)
        return [np.zeros(1)]


def loader(times: dict[str, float], unavailable: tuple[str, ...] = ()):
    loaded = []

    def load(name: str) -> FakeBackend:
        if name in unavailable:
            raise BackendUnavailable(f"backend {name} needs a package")
        loaded.append(name)
        return FakeBackend(name, times[name])

    return load, loaded


def test_reduced_precision_is_a_candidate_only_where_its_gate_passed_and_the_cpu_has_bf16():
    names, skipped = candidates({}, bf16=True)
    assert names == ["onnxruntime", "openvino-fp32"]
    assert set(skipped) == {"openvino-mixed", "openvino", "onnxruntime-int8"}
    assert all("no accuracy gate" in why for why in skipped.values())
    meta = gate_meta(openvino_mixed=True, openvino=False, onnxruntime_int8=True)
    names, skipped = candidates(meta, bf16=True)
    assert names == ["onnxruntime", "openvino-fp32", "openvino-mixed", "onnxruntime-int8"]
    assert "failed the accuracy gate (worst drop 2.00 points)" == skipped["openvino"]
    names, skipped = candidates(meta, bf16=False)
    assert "openvino-mixed" not in names and skipped["openvino-mixed"] == "this CPU has no BF16"
    assert "onnxruntime-int8" in names  # int8 does not need BF16


def test_a_malformed_gate_is_a_model_error():
    with pytest.raises(ModelError, match="not JSON"):
        gate_results({GATE_META_KEY: "{"})
    with pytest.raises(ModelError, match="'backends'"):
        gate_results({GATE_META_KEY: "[]"})


def test_the_fastest_candidate_is_kept_and_the_choice_is_recorded():
    load, loaded = loader({"onnxruntime": 30, "openvino-fp32": 20, "openvino-mixed": 8})
    chosen = select_backend(gate_meta(openvino_mixed=True), load, {}, bf16=True)
    assert chosen.info.name == "openvino-mixed"
    sel = chosen.info.details["selection"]
    assert sel["mode"] == "auto" and set(sel["network_ms"]) == {"onnxruntime", "openvino-fp32", "openvino-mixed"}
    assert sel["network_ms"]["openvino-mixed"] < sel["network_ms"]["onnxruntime"]
    assert "openvino" in sel["not_candidates"] and loaded == ["onnxruntime", "openvino-fp32", "openvino-mixed"]


def test_a_gain_within_the_noise_keeps_the_reference_and_a_missing_runtime_is_skipped():
    ms = 40.0
    load, _ = loader({"onnxruntime": ms, "openvino-fp32": ms * (1 - MIN_GAIN / 4)})
    chosen = select_backend({}, load, {}, bf16=False)
    assert chosen.info.name == REFERENCE
    assert "faster than onnxruntime" in chosen.info.details["selection"]["reason"]
    load, _ = loader({"onnxruntime": 5}, unavailable=("openvino-fp32",))
    chosen = select_backend({}, load, {}, bf16=False)
    assert chosen.info.name == REFERENCE
    assert "needs a package" in chosen.info.details["selection"]["not_candidates"]["openvino-fp32"]


def test_auto_on_the_packaged_model_times_the_reference_and_reports_the_choice():
    det = Detector(MODEL, intra_op_threads=1, backend="auto")
    public = det.info.public()["backend"]
    assert public["selection"]["mode"] == "auto"
    assert REFERENCE in public["selection"]["network_ms"]
    assert public["name"] in public["selection"]["network_ms"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("gate_data")
    generate_dataset(out, 3, seed=45, val_fraction=1.0, progress=False)
    return out


def test_gate_backends_records_a_passed_fp32_backend_that_auto_then_accepts(dataset, tmp_path, capsys):
    out = tmp_path / "gated.onnx"
    assert main(["gate-backends", "--model", str(MODEL), "--data", str(dataset), "--backends", "openvino-fp32",
                 "--record", str(out), "--threads", "1", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "3 frames" in printed and "openvino-fp32" in printed and "passed" in printed
    gate = json.loads(parse_metadata(out.read_bytes())[GATE_META_KEY])
    assert gate["reference"] == REFERENCE and gate["frames"] == 3
    entry = gate["backends"]["openvino-fp32"]
    assert entry["passed"] and entry["worst_drop"] <= 0.5 and len(entry["drops"]) == 9
    assert gate_results(parse_metadata(out.read_bytes()))["openvino-fp32"]["passed"]
    # the model is otherwise the same file
    def rest(path: Path) -> dict:
        return {k: v for k, v in parse_metadata(path.read_bytes()).items() if k != GATE_META_KEY}

    assert rest(out) == rest(MODEL)


def test_gate_backends_refuses_a_missing_folder_and_an_unknown_backend(dataset, tmp_path, capsys):
    assert main(["gate-backends", "--model", str(MODEL), "--data", str(dataset),
                 "--record", str(tmp_path / "no" / "m.onnx")]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["gate-backends", "--model", str(MODEL), "--data", str(dataset), "--backends", "auto"])
    assert exc.value.code == 2


def test_a_failed_gate_recorded_in_the_model_keeps_auto_off_that_backend(tmp_path):
    model = tmp_path / "m.onnx"
    model.write_bytes(with_metadata(MODEL.read_bytes(), gate_meta(openvino_mixed=False, openvino=False)))
    det = Detector(model, intra_op_threads=1, backend="auto")
    sel = det.info.public()["backend"]["selection"]
    assert det.info.backend.name in ("onnxruntime", "openvino-fp32")
    assert sel["not_candidates"]["openvino-mixed"].startswith("failed the accuracy gate")


def test_the_packaged_model_records_its_gate_on_500_validation_frames():
    meta = parse_metadata(MODEL.read_bytes())
    gate = json.loads(meta[GATE_META_KEY])
    assert gate["frames"] >= 500 and gate["reference"] == REFERENCE
    entries = gate_results(meta)
    assert {"openvino-mixed", "openvino", "openvino-fp32"} <= set(entries)
    for entry in entries.values():  # each verdict follows from its own drops
        assert entry["passed"] == (max(entry["drops"].values()) <= gate["tolerance_points"])
