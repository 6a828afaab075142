"""`export --quantize int8`: QDQ around the convolutions only; RoiAlign, NMS and the heads stay float."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest

from export.onnx_export import read_metadata
from stereo_rcnn.cli import main

FLOAT_OPS = ("RoiAlign", "NonMaxSuppression", "Gemm", "MatMul", "TopK", "Softmax", "Exp")


def test_int8_graph_quantises_convolutions_only(exported) -> None:
    assert exported["rc"] == 0
    proto = onnx.load(str(exported["int8"]))
    dequantized = {n.output[0] for n in proto.graph.node if n.op_type == "DequantizeLinear"}
    convs = [n for n in proto.graph.node if n.op_type == "Conv"]
    assert convs and all(n.input[0] in dequantized and n.input[1] in dequantized for n in convs)
    # the feature maps a RoiAlign reads may be the dequantised copy the next Conv reads too, but
    # the RoIs, the NMS inputs and the heads' weights are never quantised, nor any float op's output
    quantized_inputs = {n.input[0] for n in proto.graph.node if n.op_type == "QuantizeLinear"}
    float_nodes = [n for n in proto.graph.node if n.op_type in FLOAT_OPS]
    assert {"RoiAlign", "NonMaxSuppression", "Gemm"} <= {n.op_type for n in float_nodes}
    for n in float_nodes:
        exact_inputs = n.input[1:] if n.op_type == "RoiAlign" else n.input
        assert not set(exact_inputs) & dequantized, n.op_type
        assert not set(n.output) & quantized_inputs, n.op_type
    fp32 = onnx.load(str(exported["fp32"]))
    assert not any(n.op_type in ("QuantizeLinear", "DequantizeLinear") for n in fp32.graph.node)


def test_int8_metadata_and_record(exported) -> None:
    meta = read_metadata(exported["int8"])
    fp32_meta = read_metadata(exported["fp32"])
    assert {k: v for k, v in meta.items() if k != "stereo_rcnn.quantization"} == fp32_meta
    q = json.loads(meta["stereo_rcnn.quantization"])
    assert q["op_types"] == ["Conv"] and q["calibration_pairs"] == 3
    record = exported["record"]
    assert record["int8"]["num_quantized_conv"] == record["int8"]["num_conv"] > 0
    assert record["int8"]["bytes"] < record["fp32"]["bytes"]
    assert len(record["check_int8"]) == len(record["check"]["pairs"]) - 1


# ---------------------------------------------------------------------------------------------
# `stereo-rcnn quantize` on the packaged lite model, and int8 gated against fp32

MIN_SCORE = 0.5  # the reference objects that must survive int8
MIN_IOU = 0.8  # left-box overlap of each with its int8 counterpart
# share of the reference objects int8 must keep; measured on the shipped model 2.0.0: 12 of 14
# (the 1.0.0 model kept more; the gate guards against a broken quantizer, not for parity)
MIN_KEPT = 0.8


@pytest.fixture(scope="module")
def quantized_lite(tmp_path_factory) -> dict:
    """The packaged lite model copied and quantised through the CLI (4 synthetic calibration frames)."""
    from service.settings import default_model_path

    root = tmp_path_factory.mktemp("quantize_cli")
    model = root / "lite.onnx"
    shutil.copy(default_model_path(), model)
    rc = main(["quantize", "--model", str(model), "--calibration-count", "4"])
    return {"rc": rc, "fp32": model, "int8": root / "lite.int8.onnx"}


def _box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area = lambda x: np.prod(np.clip(x[:, 2:] - x[:, :2], 0, None), axis=1)  # noqa: E731
    return inter / np.maximum(area(a)[:, None] + area(b)[None, :] - inter, 1e-9)


def test_quantize_cli_writes_the_sibling_the_int8_backend_serves(quantized_lite) -> None:
    from service.inference.detector import Detector

    assert quantized_lite["rc"] == 0 and quantized_lite["int8"].is_file()
    q = json.loads(read_metadata(quantized_lite["int8"])["stereo_rcnn.quantization"])
    assert q["source_sha256"] == hashlib.sha256(quantized_lite["fp32"].read_bytes()).hexdigest()
    assert q["calibration_pairs"] == 4
    det = Detector(quantized_lite["fp32"], intra_op_threads=1, backend="onnxruntime-int8")
    assert det.info.backend.precision == "int8" and Path(det.info.backend.file) == quantized_lite["int8"]


def test_quantize_cli_refuses_bad_input(tmp_path, quantized_lite, capsys) -> None:
    assert main(["quantize", "--model", str(tmp_path / "missing.onnx")]) == 2
    assert main(["quantize", "--model", str(quantized_lite["int8"])]) == 2
    assert "already quantised" in capsys.readouterr().err


def test_int8_keeps_the_fp32_objects_on_the_check_pairs(quantized_lite) -> None:
    """The gate in the tests: on the export check's synthetic pairs and the demo pair, int8 returns
    at least 80 % of the fp32 objects with score >= 0.5, same label, left box at IoU >= 0.8."""
    from export.parity import default_check_pairs, make_session, network_inputs, run_onnx
    from geometry.calib import read_calib
    from geometry.kitti.dataset import read_rgb
    from model.config import config_from_dict
    from service.settings import demo_dir

    cfg = config_from_dict(json.loads(read_metadata(quantized_lite["fp32"])["stereo_rcnn.config"]))
    pairs = [(left, right) for _, left, right in default_check_pairs(cfg, seed=5)]
    fx = read_calib(demo_dir() / "calib.txt").stereo.fx
    pairs.append(network_inputs(read_rgb(demo_dir() / "left.png"), read_rgb(demo_dir() / "right.png"), cfg, fx))
    fp32, int8 = make_session(str(quantized_lite["fp32"]), 1), make_session(str(quantized_lite["int8"]), 1)
    total = kept = 0
    for left, right in pairs:
        ref, got = run_onnx(fp32, left, right), run_onnx(int8, left, right)
        sel = ref.scores >= MIN_SCORE
        total += int(sel.sum())
        if not sel.any() or not len(got):
            continue
        iou = _box_iou(ref.boxes_left[sel], got.boxes_left)
        iou[ref.labels[sel][:, None] != got.labels[None, :]] = 0.0
        kept += int((iou.max(axis=1) >= MIN_IOU).sum())
    assert total >= 5, "the reference finds too few objects for the comparison to mean anything"
    assert kept >= MIN_KEPT * total, f"int8 kept {kept} of {total} fp32 objects"
