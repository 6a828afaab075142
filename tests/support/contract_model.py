"""A small ONNX graph that follows the model contract of docs/CONTRACTS.md, for the service tests.

It is a real, data-dependent detector of a toy world: an object of class k (k = 0, 1, 2) is a
region whose channel k (R, G or B of the network input) is > 128 while the other two are < 64.
For each colour present in both images it emits one detection: ``boxes_left`` / ``boxes_right``
are that colour's bounding boxes in the left / right input (pixel-edge coordinates), ``scores`` the
mean of channel k over the left region / 255, ``boundary_u`` the left box's x1, x2,
``keypoint_u`` a point 5 % inside its left edge with ``keypoint_corner`` k, constant dimensions and
alpha, and (unless built with ``keypoint_score=None``, like a graph exported before that output
existed) a constant ``keypoint_score``. N is 0 to 3 and depends on the pixels, and the zero padding is never an object, so the
boxes it reports scale exactly with the input policy's resize: the service must map them back.

:func:`render_pair` draws such a scene consistently with a stereo camera, so that the depth the
pipeline estimates can be checked against the depth used to draw it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from geometry.calib import RectifiedStereo
from geometry.detections import OUTPUT_NAMES

DIMENSIONS_HWL = (1.5, 1.6, 3.9)
ALPHA = -1.5707963
CLASSES = ["Car"]
_BIG = 1.0e9


class _Graph:
    def __init__(self) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.inits: list[onnx.TensorProto] = []
        self._n = 0

    def const(self, value, dtype=np.float32) -> str:
        name = f"c{self._n}"
        self._n += 1
        self.inits.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def op(self, op_type: str, *inputs: str, **attrs) -> str:
        name = f"t{self._n}"
        self._n += 1
        self.nodes.append(helper.make_node(op_type, list(inputs), [name], **attrs))
        return name

    def op_to(self, out: str, op_type: str, *inputs: str, **attrs) -> str:
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], **attrs))
        return out


def _colour_box(g: _Graph, image: str, k: int) -> dict[str, str]:
    """Nodes finding the colour-k region of one [1, 3, H, W] input: box [4], present, mean score."""
    chw = g.op("Gather", image, g.const(0, np.int64), axis=0)  # [3, H, W]
    chans = [g.op("Gather", chw, g.const(c, np.int64), axis=0) for c in range(3)]  # [H, W] each
    others = [c for c in range(3) if c != k]
    hi = g.op("Greater", chans[k], g.const(128.0))
    lo1 = g.op("Less", chans[others[0]], g.const(64.0))
    lo2 = g.op("Less", chans[others[1]], g.const(64.0))
    mask = g.op("Cast", g.op("And", hi, g.op("And", lo1, lo2)), to=TensorProto.FLOAT)  # [H, W]
    col = g.op("ReduceMax", mask, g.const([0], np.int64), keepdims=0)  # [W]
    row = g.op("ReduceMax", mask, g.const([1], np.int64), keepdims=0)  # [H]
    shape = g.op("Shape", image)
    out = {}
    for axis_vec, size_idx, lo_name, hi_name in ((col, 3, "x1", "x2"), (row, 2, "y1", "y2")):
        size = g.op("Cast", g.op("Gather", shape, g.const(size_idx, np.int64), axis=0), to=TensorProto.FLOAT)
        coords = g.op("Range", g.const(0.0), size, g.const(1.0))
        on = g.op("Greater", axis_vec, g.const(0.5))
        out[lo_name] = g.op("ReduceMin", g.op("Where", on, coords, g.const(_BIG)), keepdims=0)
        out[hi_name] = g.op("ReduceMax", g.op("Where", on, g.op("Add", coords, g.const(1.0)), g.const(-_BIG)),
                            keepdims=0)
    out["present"] = g.op("Greater", g.op("ReduceMax", col, keepdims=0), g.const(0.5))
    total = g.op("ReduceSum", g.op("Mul", chans[k], mask), keepdims=0)
    count = g.op("Max", g.op("ReduceSum", mask, keepdims=0), g.const(1.0))
    out["score"] = g.op("Div", g.op("Div", total, count), g.const(255.0))
    box = [g.op("Unsqueeze", out[n], g.const([0], np.int64)) for n in ("x1", "y1", "x2", "y2")]
    out["box"] = g.op("Concat", *box, axis=0)  # [4]
    return out


def build_contract_model(path: str | Path, *, scale: float | None = 0.5, short_side: int | None = None,
                         max_side: int | None = None, pad_multiple: int = 32, name: str = "contract",
                         version: str = "0.0.1", keypoint_score: float | None = 0.9) -> Path:
    """Write the contract graph to ``path`` (opset 18) and return the path."""
    g = _Graph()
    per_k = []
    for k in range(3):
        lft = _colour_box(g, "left", k)
        rgt = _colour_box(g, "right", k)
        per_k.append((lft, rgt))

    def stack(items: list[str]) -> str:
        return g.op("Concat", *[g.op("Unsqueeze", t, g.const([0], np.int64)) for t in items], axis=0)

    present = stack([g.op("And", l["present"], r["present"]) for l, r in per_k])  # [3] bool
    boxes_left = stack([l["box"] for l, _ in per_k])  # [3, 4]
    boxes_right = stack([r["box"] for _, r in per_k])
    scores = stack([l["score"] for l, _ in per_k])  # [3]
    x1 = stack([l["x1"] for l, _ in per_k])
    x2 = stack([l["x2"] for l, _ in per_k])
    keypoint_u = g.op("Add", x1, g.op("Mul", g.op("Sub", x2, x1), g.const(0.05)))
    boundary_u = g.op("Concat", g.op("Unsqueeze", x1, g.const([1], np.int64)),
                      g.op("Unsqueeze", x2, g.const([1], np.int64)), axis=1)  # [3, 2]
    full = {
        "scores": scores,
        "labels": g.const([1, 1, 1], np.int64),
        "boxes_left": boxes_left,
        "boxes_right": boxes_right,
        "dimensions": g.const([DIMENSIONS_HWL] * 3),
        "alpha": g.const([ALPHA] * 3),
        "keypoint_u": keypoint_u,
        "keypoint_corner": g.const([0, 1, 2], np.int64),
        "boundary_u": boundary_u,
    }
    if keypoint_score is not None:
        full["keypoint_score"] = g.const([keypoint_score] * 3)
    names = [n for n in OUTPUT_NAMES if n in full]
    for out_name in names:
        g.op_to(out_name, "Compress", full[out_name], present, axis=0)

    image_type = helper.make_tensor_type_proto(TensorProto.FLOAT, [1, 3, "H", "W"])
    inputs = [helper.make_value_info(n, image_type) for n in ("left", "right")]
    out_types = {"scores": (TensorProto.FLOAT, ["N"]), "labels": (TensorProto.INT64, ["N"]),
                 "boxes_left": (TensorProto.FLOAT, ["N", 4]), "boxes_right": (TensorProto.FLOAT, ["N", 4]),
                 "dimensions": (TensorProto.FLOAT, ["N", 3]), "alpha": (TensorProto.FLOAT, ["N"]),
                 "keypoint_u": (TensorProto.FLOAT, ["N"]), "keypoint_corner": (TensorProto.INT64, ["N"]),
                 "boundary_u": (TensorProto.FLOAT, ["N", 2]), "keypoint_score": (TensorProto.FLOAT, ["N"])}
    outputs = [helper.make_tensor_value_info(n, *out_types[n]) for n in names]
    graph = helper.make_graph(g.nodes, "stereo_rcnn_contract", inputs, outputs, initializer=g.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)],
                              producer_name="tests.service.contract_model")
    model.ir_version = 9
    policy = {"scale": scale, "short_side": short_side, "max_side": max_side, "pad_multiple": pad_multiple,
              "color": "RGB", "range": [0, 255]}
    meta = {
        "stereo_rcnn.config": json.dumps({"preset": "contract", "name": "contract", "input_scale": scale}),
        "stereo_rcnn.classes": json.dumps(CLASSES),
        "stereo_rcnn.input_policy": json.dumps(policy),
        "stereo_rcnn.dimension_priors": json.dumps({"Car": list(DIMENSIONS_HWL)}),
        "stereo_rcnn.training": json.dumps({"epoch": 0, "step": 0, "metrics": {}}),
        "stereo_rcnn.exporter_version": "contract-test",
        "stereo_rcnn.name": name,
        "stereo_rcnn.version": version,
    }
    onnx.helper.set_model_props(model, meta)
    onnx.checker.check_model(model, full_check=True)
    path = Path(path)
    onnx.save(model, str(path))
    return path


def render_pair(stereo: RectifiedStereo, objects: list[dict], *, width: int = 640, height: int = 192,
                seed: int = 0) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Draw a toy scene: dark noise plus one textured coloured box per object.

    objects: dicts with ``colour`` (0, 1, 2), ``x`` (lateral, m), ``z`` (depth, m), in ``rect``,
    optionally ``texture`` (lo, hi) of the object's channel (default 150-255; lo must exceed 128);
    each is drawn as the image of a fronto-parallel ``w x h`` rectangle (dimensions of the contract
    model) standing on the ground plane 1.65 m below the camera. Returns (left, right) (H, W, 3)
    uint8 RGB and, per object, the drawn left/right boxes (pixel edges) and the disparity.
    """
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 50, size=(height, width, 3), dtype=np.uint8)
    right = rng.integers(0, 50, size=(height, width, 3), dtype=np.uint8)
    h_m, w_m, _ = DIMENSIONS_HWL
    drawn = []
    for obj in objects:
        x, z, k = float(obj["x"]), float(obj["z"]), int(obj["colour"])
        corners = np.array([[x - w_m / 2, 1.65 - h_m, z], [x + w_m / 2, 1.65, z]])
        (ul1, vt), (ul2, vb) = stereo.project_left(corners)
        (ur1, _), (ur2, _) = stereo.project_right(corners)
        rows = slice(int(round(vt)), int(round(vb)))
        tex_h = rows.stop - rows.start
        tex_w = int(round(ul2)) - int(round(ul1))
        lo, hi = obj.get("texture", (150, 256))
        texture = rng.integers(lo, hi, size=(tex_h, tex_w), dtype=np.uint8)
        for img, u1 in ((left, ul1), (right, ur1)):
            c0 = int(round(u1))
            patch = np.zeros((tex_h, tex_w, 3), dtype=np.uint8)
            patch[:, :, k] = texture
            img[rows, c0:c0 + tex_w] = patch
        drawn.append({"box_left": [round(ul1), rows.start, round(ul1) + tex_w, rows.stop],
                      "box_right": [round(ur1), rows.start, round(ur1) + tex_w, rows.stop],
                      "disparity_px": float(ul1 - ur1), "score": float(texture.mean() / 255.0)})
    return left, right, drawn
