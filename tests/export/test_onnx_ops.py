"""export.onnx_ops: the custom ops exported to ONNX RoiAlign / NonMaxSuppression agree with torch."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from export.onnx_ops import CUSTOM_TRANSLATION_TABLE, ONNX_OPSET
from model.ops import nms, roi_align


class _TwoOps(torch.nn.Module):
    """A conv feature map, NMS over given boxes, RoIAlign of the kept boxes."""

    def __init__(self) -> None:
        super().__init__()
        gen = torch.Generator().manual_seed(0)
        self.conv = torch.nn.Conv2d(3, 4, 3, stride=2, padding=1)
        with torch.no_grad():
            self.conv.weight.copy_(torch.randn(self.conv.weight.shape, generator=gen))

    def forward(self, image: torch.Tensor, boxes: torch.Tensor, scores: torch.Tensor):
        features = self.conv(image)                                        # (1, 4, H/2, W/2)
        keep = nms(boxes, scores, 0.5, 0.3, 5)
        kept = boxes[keep]
        rois = torch.cat([torch.zeros_like(kept[:, :1]), kept], dim=1)
        pooled = roi_align(features, rois, (3, 2), 0.5, 2, aligned=True)
        return keep, pooled


def _random_case(rng: np.random.Generator, height: int, width: int, num_boxes: int):
    image = rng.uniform(0, 1, (1, 3, height, width)).astype(np.float32)
    xy = rng.uniform(-10, max(width, height), (num_boxes, 2))
    wh = rng.uniform(2, 30, (num_boxes, 2))
    boxes = np.concatenate([xy, xy + wh], axis=1).astype(np.float32)
    scores = rng.uniform(0, 1, num_boxes).astype(np.float32)
    return image, boxes, scores


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[torch.nn.Module, ort.InferenceSession, onnx.ModelProto]:
    module = _TwoOps().eval()
    rng = np.random.default_rng(0)
    example = tuple(torch.from_numpy(a) for a in _random_case(rng, 40, 56, 12))
    h, w, n = torch.export.Dim("h", min=8), torch.export.Dim("w", min=8), torch.export.Dim("n")
    path = tmp_path_factory.mktemp("onnx_ops") / "two_ops.onnx"
    torch.onnx.export(module, example, str(path), dynamo=True, opset_version=ONNX_OPSET,
                      custom_translation_table=CUSTOM_TRANSLATION_TABLE,
                      input_names=["image", "boxes", "scores"], output_names=["keep", "pooled"],
                      dynamic_shapes={"image": {2: h, 3: w}, "boxes": {0: n}, "scores": {0: n}},
                      verbose=False)
    model_proto = onnx.load(str(path))
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return module, session, model_proto


def test_graph_uses_onnx_roialign_and_nms(exported) -> None:
    _, _, model_proto = exported
    ops = {node.op_type for node in model_proto.graph.node}
    assert {"RoiAlign", "NonMaxSuppression"} <= ops
    assert not [n for n in model_proto.graph.node if n.domain not in ("", "ai.onnx")]
    assert max(o.version for o in model_proto.opset_import if o.domain in ("", "ai.onnx")) == ONNX_OPSET
    roi = next(n for n in model_proto.graph.node if n.op_type == "RoiAlign")
    attrs = {a.name: onnx.helper.get_attribute_value(a) for a in roi.attribute}
    assert attrs["coordinate_transformation_mode"] == b"half_pixel" and attrs["mode"] == b"avg"


@pytest.mark.parametrize("height,width,num_boxes", [(40, 56, 12), (23, 71, 30), (64, 33, 1), (32, 32, 0)])
def test_onnxruntime_matches_torch(exported, height: int, width: int, num_boxes: int) -> None:
    module, session, _ = exported
    rng = np.random.default_rng(height * 1000 + width + num_boxes)
    image, boxes, scores = _random_case(rng, height, width, num_boxes)
    with torch.no_grad():
        keep_t, pooled_t = module(*(torch.from_numpy(a) for a in (image, boxes, scores)))
    keep_o, pooled_o = session.run(None, {"image": image, "boxes": boxes, "scores": scores})
    assert keep_o.dtype == np.int64
    np.testing.assert_array_equal(keep_o, keep_t.numpy())
    assert pooled_o.shape == tuple(pooled_t.shape)
    np.testing.assert_allclose(pooled_o, pooled_t.numpy(), atol=1e-4, rtol=1e-4)
    if num_boxes > 3:
        assert len(keep_o) > 0


def test_no_box_passes_the_score_threshold(exported) -> None:
    module, session, _ = exported
    image, boxes, scores = _random_case(np.random.default_rng(5), 40, 40, 8)
    scores[:] = 0.1  # all under the 0.3 threshold
    keep_o, pooled_o = session.run(None, {"image": image, "boxes": boxes, "scores": scores})
    assert keep_o.shape == (0,) and pooled_o.shape == (0, 4, 3, 2)
    keep_t, _ = module(*(torch.from_numpy(a) for a in (image, boxes, scores)))
    assert keep_t.shape == (0,)


def test_roialign_edge_cases_match_onnxruntime(tmp_path) -> None:
    """RoIs over the borders, tiny, outside, at several scales and sampling ratios, both modes."""
    rng = np.random.default_rng(7)
    features = rng.normal(size=(1, 5, 13, 17)).astype(np.float32)
    rois = np.array([[0, 2, 3, 20, 14], [0, -6, -3, 9, 7], [0, 25, 10, 80, 60], [0, 5, 5, 5.5, 5.2],
                     [0, 70, 50, 90, 60], [0, 0, 0, 68, 52]], dtype=np.float32)

    class _Align(torch.nn.Module):
        def __init__(self, aligned: bool) -> None:
            super().__init__()
            self.aligned = aligned

        def forward(self, f, r):
            return roi_align(f, r, (4, 3), 0.25, 3, aligned=self.aligned)

    for aligned in (True, False):
        path = tmp_path / f"align_{aligned}.onnx"
        ft, rt = torch.from_numpy(features), torch.from_numpy(rois)
        torch.onnx.export(_Align(aligned).eval(), (ft, rt), str(path), dynamo=True, opset_version=ONNX_OPSET,
                          custom_translation_table=CUSTOM_TRANSLATION_TABLE,
                          input_names=["f", "r"], output_names=["out"])
        got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(
            None, {"f": features, "r": rois})[0]
        np.testing.assert_allclose(got, _Align(aligned)(ft, rt).numpy(), atol=1e-5, rtol=1e-5)
