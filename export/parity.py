"""PyTorch against onnxruntime on the same stereo pairs: the detection sets must be identical.

Two runs agree on a pair when they find the same number of detections and the detections match
one to one (same label, left and right boxes within ``BOX_TOL_PX``), and each matched pair agrees
on every output: scores within ``SCORE_TOL``, keypoint/boundary u within ``BOX_TOL_PX``,
dimensions within ``DIM_TOL_M``, alpha within ``ALPHA_TOL_RAD``, the same keypoint corner.
Matching is by geometry rather than by row, so two detections with near-equal scores listed in a
different order still count as the same set.

:func:`check_parity` runs a model and an ONNX file on pairs; :func:`default_check_pairs` gives the
pairs ``export --check`` uses: two image sizes rendered by the synthetic scene generator (so that
a model trained on it finds objects) and a featureless grey pair (which should give no detection).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from geometry.calib import KITTI_P2
from geometry.detections import OUTPUT_NAMES, Detections
from model.config import StereoRCNNConfig
from model.predict import preprocess
from model.stereo_rcnn import StereoRCNN

BOX_TOL_PX = 0.01
SCORE_TOL = 1e-4
DIM_TOL_M = 1e-3
ALPHA_TOL_RAD = 1e-3
# the class-logit bias as the exporter names it (parameter path under DetectionGraph.model)
CLASS_BIAS_INITIALIZER = "model.roi_heads.box_head.cls_score.bias"
REJECT_LOGIT = 100.0


@dataclass
class PairResult:
    """One pair: its network-input size, detection counts and the largest differences found."""

    name: str
    height: int
    width: int
    num_torch: int
    num_onnx: int
    max_diff: dict[str, float] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def as_dict(self) -> dict:
        return {"name": self.name, "height": self.height, "width": self.width, "num_torch": self.num_torch,
                "num_onnx": self.num_onnx, "max_diff": self.max_diff, "problems": self.problems, "ok": self.ok}


@dataclass
class ParityReport:
    pairs: list[PairResult]

    @property
    def ok(self) -> bool:
        return all(p.ok for p in self.pairs)

    def summary(self) -> str:
        lines = []
        for p in self.pairs:
            diffs = ", ".join(f"{k} {v:.2g}" for k, v in p.max_diff.items())
            status = "ok" if p.ok else "MISMATCH: " + "; ".join(p.problems)
            lines.append(f"{p.name} {p.width}x{p.height}: torch {p.num_torch} / onnx {p.num_onnx} detections"
                         f"{' (max diff ' + diffs + ')' if diffs else ''}: {status}")
        return "\n".join(lines)

    def as_dict(self) -> dict:
        return {"ok": self.ok, "pairs": [p.as_dict() for p in self.pairs],
                "tolerances": {"box_px": BOX_TOL_PX, "score": SCORE_TOL, "dimensions_m": DIM_TOL_M,
                               "alpha_rad": ALPHA_TOL_RAD}}


def _optional_diff(a: np.ndarray, b: np.ndarray) -> float:
    """Max |a - b| of an optional output: NaN on both sides where the model does not give it;
    NaN on one side only is a mismatch (inf)."""
    if not np.array_equal(np.isnan(a), np.isnan(b)):
        return float("inf")
    return float(np.nan_to_num(np.abs(a - b), nan=0.0).max())


def compare_detections(name: str, dets_torch: Detections, dets_onnx: Detections, height: int,
                       width: int) -> PairResult:
    """Match the two detection sets one to one and record every disagreement."""
    result = PairResult(name, height, width, len(dets_torch), len(dets_onnx))
    if len(dets_torch) != len(dets_onnx):
        result.problems.append(f"{len(dets_torch)} torch vs {len(dets_onnx)} onnx detections")
        return result
    if len(dets_torch) == 0:
        return result
    boxes_t = np.concatenate([dets_torch.boxes_left, dets_torch.boxes_right], axis=1)   # (N, 8)
    boxes_o = np.concatenate([dets_onnx.boxes_left, dets_onnx.boxes_right], axis=1)
    dist = np.abs(boxes_t[:, None, :] - boxes_o[None, :, :]).max(axis=2)                 # (N, N)
    dist = np.where(dets_torch.labels[:, None] == dets_onnx.labels[None, :], dist, np.inf)
    match = dist.argmin(axis=1)
    matched_dist = dist[np.arange(len(match)), match]
    if np.unique(match).size != match.size or not np.all(matched_dist <= BOX_TOL_PX):
        worst = float(matched_dist.max())
        result.problems.append(f"detections do not match one to one (worst box distance {worst:.4g} px)")
        result.max_diff["boxes_px"] = worst
        return result
    o = dets_onnx[match]
    diffs = {
        "boxes_px": float(matched_dist.max()),
        "scores": float(np.abs(dets_torch.scores - o.scores).max()),
        "keypoint_score": _optional_diff(dets_torch.keypoint_score, o.keypoint_score),
        "projected_boxes_px": max(_optional_diff(dets_torch.projected_boxes_left, o.projected_boxes_left),
                                  _optional_diff(dets_torch.projected_boxes_right, o.projected_boxes_right)),
        "keypoint_u_px": float(np.abs(dets_torch.keypoint_u - o.keypoint_u).max()),
        "boundary_u_px": float(np.abs(dets_torch.boundary_u - o.boundary_u).max()),
        "dimensions_m": float(np.abs(dets_torch.dimensions - o.dimensions).max()),
        "alpha_rad": float(np.abs(np.angle(np.exp(1j * (dets_torch.alpha - o.alpha)))).max()),
    }
    result.max_diff = diffs
    limits = {"boxes_px": BOX_TOL_PX, "projected_boxes_px": BOX_TOL_PX, "scores": SCORE_TOL,
              "keypoint_score": SCORE_TOL, "keypoint_u_px": BOX_TOL_PX,
              "boundary_u_px": BOX_TOL_PX, "dimensions_m": DIM_TOL_M, "alpha_rad": ALPHA_TOL_RAD}
    for key, limit in limits.items():
        if diffs[key] > limit:
            result.problems.append(f"{key} differ by {diffs[key]:.4g} > {limit:g}")
    corners = int(np.sum(dets_torch.keypoint_corner != o.keypoint_corner))
    if corners:
        result.problems.append(f"{corners} keypoint corners differ")
    return result


def run_torch(model: StereoRCNN, left: np.ndarray, right: np.ndarray) -> Detections:
    """Network-input (1, 3, H, W) float32 arrays -> the model's detections (network pixels)."""
    with torch.no_grad():
        outputs, _ = model.eval()(torch.from_numpy(left), torch.from_numpy(right))
    return Detections.from_outputs({k: outputs[0][k].cpu().numpy() for k in OUTPUT_NAMES if k in outputs[0]})


def run_onnx(session, left: np.ndarray, right: np.ndarray) -> Detections:
    """The same through an onnxruntime InferenceSession."""
    names = [n for n in OUTPUT_NAMES if n in {o.name for o in session.get_outputs()}]
    values = session.run(names, {"left": left, "right": right})
    return Detections.from_outputs(dict(zip(names, values)))


def make_session(model_path: str, threads: int = 1, overrides: dict[str, np.ndarray] | None = None):
    """An onnxruntime CPU session; ``overrides`` replace named initializers (weights) in it."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    kept_alive = []
    for name, value in (overrides or {}).items():
        ort_value = ort.OrtValue.ortvalue_from_numpy(np.ascontiguousarray(value))
        kept_alive.append(ort_value)  # the session reads the buffer: keep it alive with the session
        opts.add_initializer(name, ort_value)
    session = ort.InferenceSession(str(model_path), sess_options=opts, providers=["CPUExecutionProvider"])
    session._stereo_rcnn_overrides = kept_alive
    return session


def network_inputs(left_rgb: np.ndarray, right_rgb: np.ndarray, cfg: StereoRCNNConfig, focal_px: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 RGB pair of a camera of focal length ``focal_px`` -> the graph's (1, 3, h, w)
    float32 inputs (resized, padded)."""
    left, right, _ = preprocess(left_rgb, right_rgb, cfg, focal_px)
    return left.numpy().astype(np.float32), right.numpy().astype(np.float32)


def default_check_pairs(cfg: StereoRCNNConfig, seed: int = 0) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Named (left, right) network-input pairs: synthetic scenes at two image sizes and a grey pair.

    The scenes are rendered at KITTI's 1242x375 and at a 0.7 crop-free rescale of it, so the
    network sees two different (H, W) after the input policy.
    """
    from geometry.synth.render import render_frame
    from geometry.synth.settings import SynthSettings

    pairs = []
    for i, image_scale in enumerate((1.0, 0.7)):
        frame = render_frame(np.random.default_rng([seed, i]), SynthSettings(image_scale=image_scale))
        left, right = network_inputs(frame.left, frame.right, cfg, float(frame.calib.P2[0, 0]))
        pairs.append((f"synthetic{i}", left, right))
    # faint noise on grey rather than a constant image: a constant image makes many proposals
    # tie exactly, and tied scores are ordered differently by torch and by onnxruntime
    rng = np.random.default_rng([seed, 99])
    noise = lambda: np.clip(128 + rng.normal(0, 8, (375, 1242, 3)), 0, 255).astype(np.uint8)  # noqa: E731
    left, right = network_inputs(noise(), noise(), cfg, float(KITTI_P2[0, 0]))
    pairs.append(("featureless", left, right))
    return pairs


def check_parity(model: StereoRCNN, model_path: str, pairs: list[tuple[str, np.ndarray, np.ndarray]],
                 threads: int = 1, forced_empty: bool = True) -> ParityReport:
    """Run PyTorch and onnxruntime on every pair and compare (see the module docstring).

    With ``forced_empty`` the first pair is also run with the foreground class logits pushed
    down by :data:`REJECT_LOGIT` in both runtimes (the same weights file: only one initializer is
    overridden in the session), so the graph must carry zero detections through the keypoint
    head to its outputs whatever the model has learnt; both sides must then report none.
    """
    session = make_session(model_path, threads)
    results = []
    for name, left, right in pairs:
        dets_t = run_torch(model, left, right)
        dets_o = run_onnx(session, left, right)
        results.append(compare_detections(name, dets_t, dets_o, int(left.shape[2]), int(left.shape[3])))
    if forced_empty and pairs:
        name, left, right = pairs[0]
        # a model may name its class-logit bias differently (the official architecture's)
        bias_name = getattr(model, "class_bias_name", CLASS_BIAS_INITIALIZER[len("model."):])
        bias = model.get_parameter(bias_name)
        rejecting = bias.detach().clone()
        rejecting[1:] -= REJECT_LOGIT
        original = bias.detach().clone()
        try:
            with torch.no_grad():
                bias.copy_(rejecting)
            dets_t = run_torch(model, left, right)
        finally:
            with torch.no_grad():
                bias.copy_(original)
        value = rejecting.cpu().numpy().astype(np.float32)
        dets_o = run_onnx(make_session(model_path, threads, overrides={"model." + bias_name: value}), left, right)
        result = compare_detections(f"{name}+rejecting", dets_t, dets_o, int(left.shape[2]), int(left.shape[3]))
        if len(dets_t) or len(dets_o):
            result.problems.append("the rejecting variant must give no detection")
        results.append(result)
    return ParityReport(results)


__all__ = ["BOX_TOL_PX", "SCORE_TOL", "DIM_TOL_M", "ALPHA_TOL_RAD", "PairResult", "ParityReport",
           "compare_detections", "check_parity", "default_check_pairs", "network_inputs", "make_session",
           "run_torch", "run_onnx"]
