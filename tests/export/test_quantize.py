"""`export --quantize int8`: QDQ around the convolutions only; RoiAlign, NMS and the heads stay float."""

from __future__ import annotations

import json

import onnx

from export.onnx_export import read_metadata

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
