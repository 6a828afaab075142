"""model.stereo_rpn: union-box anchor targets, six-term regression targets, kept-by-both NMS, head shapes."""

from __future__ import annotations

import math

import numpy as np
import torch

from model.config import get_preset
from model.stereo_rcnn import build_model
from model.stereo_rpn import StereoRPNHead, kept_by_both_nms
from model.structures import StereoBoxes


def _rpn():
    return build_model(get_preset("tiny")).stereo_rpn


def _target(ignore=None):
    return {"boxes_left": torch.tensor([[100.0, 50.0, 200.0, 120.0]]),
            "boxes_right": torch.tensor([[80.0, 50.0, 180.0, 120.0]]),
            "labels": torch.tensor([1]),
            "ignore_left": torch.zeros((0, 4)) if ignore is None else torch.tensor(ignore)}


def test_anchor_on_union_box_is_positive_with_six_term_targets():
    rpn = _rpn()
    anchors = torch.tensor([[80.0, 50.0, 200.0, 120.0],    # exactly the union box
                            [100.0, 50.0, 200.0, 120.0],   # the left box: IoU 100/120 with the union
                            [300.0, 10.0, 340.0, 40.0],    # far away
                            [60.0, 50.0, 120.0, 120.0]])   # partial overlap: IoU 40/140
    labels, reg = rpn.assign_targets(anchors, _target())
    assert labels.tolist() == [1.0, 1.0, 0.0, 0.0]
    # anchor (cx, cy, w, h) = (140, 85, 120, 70); left GT (150, 85, 100, 70); right GT (130, 85, 100, 70)
    expected = torch.tensor([10 / 120, math.log(100 / 120), -10 / 120, math.log(100 / 120), 0.0, 0.0])
    torch.testing.assert_close(reg[0], expected)
    # the decoded pair of the positive anchor is the GT pair
    left, right = rpn.box_coder.decode(anchors[:1], anchors[:1], reg[:1])
    torch.testing.assert_close(left, _target()["boxes_left"])
    torch.testing.assert_close(right, _target()["boxes_right"])


def test_left_box_alone_is_not_the_objectness_reference():
    # an anchor on the right box only: IoU with the left box would be 80/120 (< 0.7 -> ignored band),
    # with the union it is 100/120 (positive): the union is the reference
    rpn = _rpn()
    labels, _ = rpn.assign_targets(torch.tensor([[80.0, 50.0, 180.0, 120.0], [300.0, 10.0, 340.0, 40.0]]),
                                   _target())
    assert labels.tolist() == [1.0, 0.0]


def test_negatives_inside_ignored_regions_are_ignored():
    rpn = _rpn()
    anchors = torch.tensor([[300.0, 10.0, 340.0, 40.0], [500.0, 10.0, 540.0, 40.0]])
    labels, _ = rpn.assign_targets(anchors, _target(ignore=[[290.0, 0.0, 360.0, 50.0]]))
    assert labels.tolist() == [-1.0, 0.0]


def test_kept_by_both_rule():
    left = torch.tensor([[0.0, 0, 10, 10], [1, 0, 11, 10], [50, 0, 60, 10], [100, 0, 110, 10]])
    right = torch.tensor([[0.0, 0, 10, 10], [30, 0, 40, 10], [1, 0, 11, 10], [80, 0, 90, 10]])
    scores = torch.tensor([0.9, 0.8, 0.7, 0.6])
    # pair 1 is suppressed on the left only, pair 2 on the right only: both go
    keep = kept_by_both_nms(StereoBoxes(left, right), scores, 0.5, 10)
    assert keep.tolist() == [0, 3]
    # order by decreasing score regardless of input order, and top_n
    perm = torch.tensor([3, 2, 1, 0])
    keep = kept_by_both_nms(StereoBoxes(left[perm], right[perm]), scores[perm], 0.5, 1)
    assert keep.tolist() == [3]


def test_head_shapes():
    head = StereoRPNHead(16, 8, 3)
    fl = [torch.randn(2, 16, 12, 20), torch.randn(2, 16, 6, 10)]
    fr = [torch.randn(2, 16, 12, 20), torch.randn(2, 16, 6, 10)]
    logits, deltas = head(fl, fr)
    assert [tuple(x.shape) for x in logits] == [(2, 3, 12, 20), (2, 3, 6, 10)]
    assert [tuple(x.shape) for x in deltas] == [(2, 18, 12, 20), (2, 18, 6, 10)]
    assert all(x.dtype == torch.float32 for x in logits + deltas)


def test_losses_are_finite_positive_and_reach_the_head():
    """The RPN in training mode on random features of a 2-image batch (one image without objects):
    both losses finite and positive, the box loss from positives only, gradients in every head layer."""
    torch.manual_seed(0)
    rpn = _rpn().train()
    size = (128, 256)  # (H, W) of the padded batch
    channels = rpn.head.conv.in_channels
    feats_l = [torch.randn(2, channels, size[0] // s, size[1] // s) for s in rpn.anchor_generator.strides]
    feats_r = [torch.randn(2, channels, size[0] // s, size[1] // s) for s in rpn.anchor_generator.strides]
    empty = {"boxes_left": torch.zeros((0, 4)), "boxes_right": torch.zeros((0, 4)),
             "labels": torch.zeros((0,), dtype=torch.int64), "ignore_left": torch.zeros((0, 4))}
    proposals, losses = rpn(feats_l, feats_r, size, targets=[_target(), empty],
                            generator=torch.Generator().manual_seed(0))
    assert set(losses) == {"rpn_cls", "rpn_box"}
    assert all(torch.isfinite(v) and v > 0 for v in losses.values()), losses
    assert len(proposals) == 2
    sum(losses.values()).backward()
    for name, p in rpn.head.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    # an image without objects has no positives: no box loss, a classification loss all the same
    _, only_empty = rpn([f[1:] for f in feats_l], [f[1:] for f in feats_r], size,
                        targets=[empty], generator=torch.Generator().manual_seed(0))
    assert float(only_empty["rpn_box"]) == 0.0 and float(only_empty["rpn_cls"]) > 0
    rpn.eval()
    _, eval_losses = rpn(feats_l, feats_r, size)
    assert eval_losses == {}


def test_eager_kept_by_both_matches_the_op_path():
    from model.ops import nms_kept_by_both

    rng = np.random.default_rng(0)
    for n, top_n in ((900, 200), (900, 5000), (300, 1), (0, 10)):
        xy = np.round(rng.uniform(0, 300, (n, 2)) / 3) * 3
        wh = rng.uniform(8, 80, (n, 2))
        left = torch.from_numpy(np.concatenate([xy, xy + wh], 1)).float()
        shift = torch.from_numpy(rng.uniform(0, 6, (n, 1))).float()
        right = left - torch.cat([shift, torch.zeros_like(shift), shift, torch.zeros_like(shift)], 1)
        scores = torch.from_numpy(np.round(rng.uniform(0, 1, n) * 50) / 50).float()
        boxes = StereoBoxes(left, right)
        want = kept_by_both_nms(boxes, scores, 0.7, top_n, 0.1)
        assert torch.equal(kept_by_both_nms(boxes, scores, 0.7, top_n, 0.1, eager=True), want)
        assert nms_kept_by_both(left, right, scores, 0.7, 0.1, 0).numel() == 0
