"""model.stereo_rcnn: the wired network's training losses and eval outputs (keys, shapes, dtypes)."""

from __future__ import annotations

import pytest
import torch

from geometry.detections import OUTPUT_NAMES
from model.config import get_preset, replace
from model.losses import LOSS_NAMES
from model.stereo_rcnn import build_model


def _target():
    return {"boxes_left": torch.tensor([[40.0, 30, 100, 70], [130, 35, 150, 50]]),
            "boxes_right": torch.tensor([[30.0, 30, 90, 70], [126, 35, 146, 50]]),
            "labels": torch.tensor([1, 1]), "dimensions": torch.tensor([[1.5, 1.6, 3.9], [1.4, 1.7, 4.2]]),
            "alpha": torch.tensor([0.3, -2.0]), "keypoint_corner": torch.tensor([2, -1]),
            "keypoint_u": torch.tensor([60.0, 0.0]), "boundary_u": torch.tensor([[40.0, 100.0], [132, 150]]),
            "ignore_left": torch.tensor([[160.0, 10, 180, 20]]),
            "projected_left": torch.tensor([[37.0, 28, 103, 72], [128, 34, 152, 51]]),
            "projected_right": torch.tensor([[27.0, 28, 93, 72], [124, 34, 148, 51]])}


def test_training_forward_returns_all_losses_and_gradients():
    """(a model with both box regressors: every loss of LOSS_NAMES)"""
    torch.manual_seed(0)
    model = build_model(replace(get_preset("tiny"), box_target="both")).train()
    left, right = torch.rand(2, 3, 96, 192) * 255, torch.rand(2, 3, 96, 192) * 255
    outputs, losses = model(left, right, [_target(), _target()], torch.Generator().manual_seed(0))
    assert outputs == []
    assert set(losses) == set(LOSS_NAMES)
    assert all(v.ndim == 0 and torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None for g in grads)
    assert float(model.backbone.body.conv1.weight.grad.abs().sum()) > 0


@pytest.mark.parametrize("box_target", ["label", "both"])
def test_eval_outputs_match_the_onnx_output_contract(box_target):
    torch.manual_seed(0)
    cfg = replace(get_preset("tiny"), box_score_thresh=0.0, box_target=box_target)
    model = build_model(cfg).eval()
    with torch.no_grad():
        outputs, losses = model(torch.rand(1, 3, 96, 192) * 255, torch.rand(1, 3, 96, 192) * 255)
    assert losses == {} and len(outputs) == 1
    det = outputs[0]
    # every output in the contract's order; the projected boxes only with the second regressor
    assert tuple(det) == tuple(n for n in OUTPUT_NAMES if box_target == "both" or not n.startswith("projected_"))
    n = det["scores"].shape[0]
    assert 0 < n <= cfg.detections_per_image
    shapes = {"scores": (n,), "labels": (n,), "boxes_left": (n, 4), "boxes_right": (n, 4), "dimensions": (n, 3),
              "alpha": (n,), "keypoint_u": (n,), "keypoint_corner": (n,), "boundary_u": (n, 2), "keypoint_score": (n,)}
    if box_target == "both":
        shapes.update(projected_boxes_left=(n, 4), projected_boxes_right=(n, 4))
    assert {k: tuple(v.shape) for k, v in det.items()} == shapes
    ints = {"labels", "keypoint_corner"}
    assert all(v.dtype == (torch.int64 if k in ints else torch.float32) for k, v in det.items())
    assert bool((det["labels"] == 1).all()) and bool(((det["keypoint_corner"] >= 0) & (det["keypoint_corner"] < 4)).all())
    assert bool((det["scores"][:-1] >= det["scores"][1:]).all())
    for key in ("boxes_left", "boxes_right"):
        b = det[key]
        assert bool((b[:, 0::2] >= 0).all() and (b[:, 0::2] <= 192).all() and (b[:, 1::2] <= 96).all())
    # an untrained net regresses dimensions near the prior and keypoints inside the box
    torch.testing.assert_close(det["dimensions"], torch.tensor(cfg.dimension_priors).expand(n, 3), atol=0.05, rtol=0)
    bl = det["boxes_left"]
    assert bool(((det["boundary_u"] >= bl[:, :1] - 1e-3) & (det["boundary_u"] <= bl[:, 2:3] + 1e-3)).all())
    # a probability, and near uniform (1 / 4B) for near-uniform keypoint logits
    bins = 2 * cfg.keypoint_roi_size
    assert bool(((det["keypoint_score"] > 0) & (det["keypoint_score"] <= 1)).all())
    assert float(det["keypoint_score"].max()) < 4.0 / (4 * bins)


def test_eval_with_nothing_above_threshold_gives_empty_outputs():
    model = build_model(replace(get_preset("tiny"), box_score_thresh=1.0)).eval()
    with torch.no_grad():
        outputs, _ = model(torch.rand(1, 3, 64, 128) * 255, torch.rand(1, 3, 64, 128) * 255)
    det = outputs[0]
    assert det["scores"].shape == (0,) and det["boxes_left"].shape == (0, 4) and det["boundary_u"].shape == (0, 2)
    assert det["keypoint_corner"].dtype == torch.int64
