"""model.roi_heads: head shapes/dtypes, level assignment, RoI sampling rule, keypoint decoding and loss."""

from __future__ import annotations

import torch

from model.config import get_preset
from model.ops import roi_align
from model.roi_heads import KeypointHead, MultiScaleRoIAlign, StereoBoxHead, decode_keypoints, keypoint_bins
from model.stereo_rcnn import build_model
from model.structures import StereoBoxes


def test_box_head_output_shapes_and_dtypes():
    head = StereoBoxHead(in_channels=8, roi_size=7, fc_dim=32, num_classes=2)
    out = head(torch.randn(5, 8, 7, 7), torch.randn(5, 8, 7, 7))
    assert {k: tuple(v.shape) for k, v in out.items()} == {
        "class_logits": (5, 3), "box_deltas": (5, 12), "dim_deltas": (5, 6), "viewpoint": (5, 4)}
    assert all(v.dtype == torch.float32 for v in out.values())
    empty = head(torch.randn(0, 8, 7, 7), torch.randn(0, 8, 7, 7))
    assert tuple(empty["box_deltas"].shape) == (0, 12)


def test_keypoint_head_is_6_by_28_after_the_height_sum():
    head = KeypointHead(in_channels=8, channels=16, num_convs=3)
    out = head(torch.randn(4, 8, 14, 14))
    assert tuple(out.shape) == (4, 6, 28) and out.dtype == torch.float32


def test_level_assignment_uses_log2():
    pool = MultiScaleRoIAlign(7, 2, canonical_size=224.0)
    boxes = torch.tensor([[0, 0, 56.0, 56.0], [0, 0, 112.0, 112.0], [0, 0, 224.0, 224.0], [0, 0, 448.0, 448.0],
                          [0, 0, 1000.0, 1000.0]])
    # k = floor(4 + log2(s / 224)): 2, 3, 4, 5, 5 (clamped) -> indices 0..3
    assert pool.levels(boxes).tolist() == [0, 1, 2, 3, 3]


def test_each_roi_is_pooled_on_its_own_level_in_training_and_eval():
    """The per-level pooling equals pooling every RoI on every level and keeping its own level's
    result (the static-shape form exported before), in eval and in training, with a level that
    gets no RoI and with no RoI at all."""
    pool = MultiScaleRoIAlign(7, 2, canonical_size=56.0)
    torch.manual_seed(0)
    feats = [torch.randn(2, 4, 64 // s, 96 // s) for s in (4, 8, 16, 32)]
    boxes = [torch.tensor([[5.0, 5, 30, 40], [10, 10, 90, 60]]), torch.tensor([[0.0, 0, 96, 64], [40, 20, 50, 30]])]
    rois = torch.cat([torch.cat([torch.full((2, 1), float(i)), b], dim=1) for i, b in enumerate(boxes)])
    levels = pool.levels(rois[:, 1:])
    assert 0 < len(set(levels.tolist())) < 4  # some level is empty
    every_level = torch.stack([roi_align(f, rois, 7, 1.0 / s, 2, True) for f, s in zip(feats, pool.strides)])
    expected = every_level[levels, torch.arange(len(rois))]
    for training in (False, True):
        pool.train(training)
        out = pool(feats, boxes)
        assert tuple(out.shape) == (4, 4, 7, 7)
        torch.testing.assert_close(out, expected, rtol=0, atol=0)
        assert tuple(pool(feats, [torch.zeros((0, 4)), torch.zeros((0, 4))]).shape) == (0, 4, 7, 7)


def test_keypoint_decoding_and_bins():
    boxes = torch.tensor([[100.0, 0, 128, 10]])   # 28 px wide: bin b covers u in [100 + b, 101 + b)
    logits = torch.zeros(1, 6, 28)
    logits[0, 2, 5] = 10.0      # corner 2, bin 5
    logits[0, 4, 1] = 10.0
    logits[0, 5, 26] = 10.0
    ku, kc, bu, ks = decode_keypoints(logits, boxes)
    assert kc.tolist() == [2] and kc.dtype == torch.int64
    # the softmax over the 4 x 28 perspective bins: e^10 against 111 bins at e^0
    torch.testing.assert_close(ks, torch.tensor([1.0 / (1.0 + 111 * torch.exp(torch.tensor(-10.0)).item())]))
    logits[0, 1, 7] = 10.0  # a tie with a second corner halves the confidence
    assert decode_keypoints(logits, boxes)[3].item() < 0.51
    torch.testing.assert_close(ku, torch.tensor([105.5]))
    torch.testing.assert_close(bu, torch.tensor([[101.5, 126.5]]))
    assert keypoint_bins(torch.tensor([105.5, 99.0, 128.5]), boxes.expand(3, 4), 28).tolist() == [5, -1, 28]


def _heads():
    model = build_model(get_preset("tiny"))
    return model.roi_heads.train()


def test_foreground_needs_both_views_to_match_the_same_gt():
    heads = _heads()
    heads.sampler.batch_size_per_image = 1000
    gt_l = torch.tensor([[100.0, 50, 200, 120]])
    gt_r = torch.tensor([[80.0, 50, 180, 120]])
    props = StereoBoxes(torch.tensor([[102.0, 50, 200, 120], [102.0, 50, 200, 120], [400.0, 50, 450, 100]]),
                        torch.tensor([[80.0, 50, 178, 120], [160.0, 50, 260, 120], [380.0, 50, 430, 100]]))
    target = {"boxes_left": gt_l, "boxes_right": gt_r, "labels": torch.tensor([1]), "ignore_left": torch.zeros(0, 4)}
    rois, labels, matched = heads.select_training_samples([props], [target], torch.Generator().manual_seed(0))
    lab = {tuple(r.tolist()): int(l) for r, l in zip(rois[0].right, labels[0])}
    assert lab[(80.0, 50.0, 178.0, 120.0)] == 1          # both views overlap: foreground
    assert lab[(160.0, 50.0, 260.0, 120.0)] == 0         # left matches, right does not: background
    assert lab[(380.0, 50.0, 430.0, 100.0)] == 0         # (bg_iou_lo = 0 in tiny)
    assert lab[(80.0, 50.0, 180.0, 120.0)] == 1          # the GT pair itself is added


def test_box_and_keypoint_losses_train_only_on_foreground():
    heads = _heads()
    torch.manual_seed(0)
    feats = [torch.randn(1, 32, 96 // s, 160 // s) for s in (4, 8, 16, 32)]
    target = {"boxes_left": torch.tensor([[40.0, 20, 100, 70]]), "boxes_right": torch.tensor([[30.0, 20, 90, 70]]),
              "labels": torch.tensor([1]), "dimensions": torch.tensor([[1.5, 1.6, 3.9]]),
              "alpha": torch.tensor([0.5]), "keypoint_corner": torch.tensor([1]),
              "keypoint_u": torch.tensor([70.0]), "boundary_u": torch.tensor([[40.0, 100.0]]),
              "ignore_left": torch.zeros(0, 4)}
    # proposals far from the GT only: the only foreground is the GT pair that sampling adds
    props = StereoBoxes(torch.tensor([[120.0, 10, 150, 40]]), torch.tensor([[110.0, 10, 140, 40]]))
    _, losses = heads(feats, feats, [props], (96, 160), [target], torch.Generator().manual_seed(0))
    assert set(losses) == {"rcnn_cls", "rcnn_box", "dimensions", "viewpoint", "keypoints"}
    assert all(torch.isfinite(v) and v.ndim == 0 for v in losses.values())
    # with dimension = prior and GT box = RoI, the dimension and box targets are zero; the head is
    # initialised near zero, so both losses are tiny; viewpoint targets (sin, cos) are not
    assert float(losses["dimensions"].detach()) < 1e-3 and float(losses["rcnn_box"].detach()) < 1e-3
    assert float(losses["viewpoint"].detach()) > 0.1
    # without any GT there is no foreground: the foreground-only losses are exactly 0
    empty = {k: v[:0] for k, v in target.items()}
    _, losses = heads(feats, feats, [props], (96, 160), [empty], torch.Generator().manual_seed(0))
    assert float(losses["dimensions"].detach()) == 0.0 and float(losses["viewpoint"].detach()) == 0.0
    assert float(losses["keypoints"].detach()) == 0.0 and float(losses["rcnn_cls"].detach()) > 0


def test_a_projected_box_model_outputs_label_boxes_and_reads_keypoints_on_its_own_boxes():
    """box_target="projected": the postprocess maps the final boxes with the config's silhouette
    (the numpy inverse used by the geometry gives the head's boxes back), and the keypoints are
    those of the unmapped boxes."""
    import numpy as np

    from geometry.pipeline.silhouette import to_projected_boxes
    from model.config import replace

    cfg = replace(get_preset("tiny"), box_target="projected", box_silhouette=((0.07, 0.01, 0.08, 0.04),))
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    assert model.roi_heads.maps_to_label_boxes
    assert "roi_heads.label_silhouette" not in model.state_dict()   # state dicts stay interchangeable
    g = torch.Generator().manual_seed(1)
    left, right = torch.rand(1, 3, 96, 160, generator=g) * 255, torch.rand(1, 3, 96, 160, generator=g) * 255
    with torch.no_grad():
        mapped = model(left, right)[0][0]
        model.roi_heads.maps_to_label_boxes = False
        raw = model(left, right)[0][0]
    assert raw["boxes_left"].shape[0] > 0
    labels = raw["labels"].numpy()
    for side in ("boxes_left", "boxes_right"):
        assert (mapped[side][:, 2] - mapped[side][:, 0] < raw[side][:, 2] - raw[side][:, 0]).all()
        back = to_projected_boxes(mapped[side].numpy(), labels, np.array(cfg.box_silhouette))
        np.testing.assert_allclose(back, raw[side].numpy(), rtol=1e-4, atol=1e-3)
    for k in ("keypoint_u", "boundary_u", "scores"):
        torch.testing.assert_close(mapped[k], raw[k])


def test_a_both_box_model_regresses_its_projected_boxes_beside_the_label_boxes():
    """box_target="both": the second regressor has its own loss towards ``projected_left/right``
    (0 where the RoI is that box, > 0 towards a wider one) and its own outputs, decoded from the
    same kept RoIs; it starts as a copy of the label regressor, and moving its weights moves only
    the projected boxes."""
    from model.config import replace

    torch.manual_seed(0)
    model = build_model(replace(get_preset("tiny"), box_target="both"))
    heads = model.roi_heads.train()
    feats = [torch.randn(1, 32, 96 // s, 160 // s) for s in (4, 8, 16, 32)]
    label_l, label_r = torch.tensor([[40.0, 20, 100, 70]]), torch.tensor([[30.0, 20, 90, 70]])
    target = {"boxes_left": label_l, "boxes_right": label_r, "labels": torch.tensor([1]),
              "dimensions": torch.tensor([[1.5, 1.6, 3.9]]), "alpha": torch.tensor([0.5]),
              "keypoint_corner": torch.tensor([1]), "keypoint_u": torch.tensor([70.0]),
              "boundary_u": torch.tensor([[40.0, 100.0]]), "ignore_left": torch.zeros(0, 4),
              "projected_left": label_l.clone(), "projected_right": label_r.clone()}
    props = StereoBoxes(torch.tensor([[120.0, 10, 150, 40]]), torch.tensor([[110.0, 10, 140, 40]]))
    _, same = heads(feats, feats, [props], (96, 160), [target], torch.Generator().manual_seed(0))
    assert set(same) == {"rcnn_cls", "rcnn_box", "rcnn_box_projected", "dimensions", "viewpoint", "keypoints"}
    torch.testing.assert_close(same["rcnn_box_projected"], same["rcnn_box"])   # same targets, same weights
    wider = {**target, "projected_left": torch.tensor([[34.0, 16, 106, 74]]),
             "projected_right": torch.tensor([[24.0, 16, 96, 74]])}
    _, apart = heads(feats, feats, [props], (96, 160), [wider], torch.Generator().manual_seed(0))
    assert float(apart["rcnn_box_projected"].detach()) > 10 * float(apart["rcnn_box"].detach()) + 1e-3
    apart["rcnn_box_projected"].backward()
    box_head = heads.box_head
    assert box_head.projected_pred.weight.grad.abs().sum() > 0 and box_head.bbox_pred.weight.grad is None

    model.eval()
    g = torch.Generator().manual_seed(1)
    left, right = torch.rand(1, 3, 96, 160, generator=g) * 255, torch.rand(1, 3, 96, 160, generator=g) * 255
    with torch.no_grad():
        start = model(left, right)[0][0]
        box_head.projected_pred.bias.view(-1, 6)[:, 1] += 0.5   # the left box's log-width delta: 10 % wider
        moved = model(left, right)[0][0]
    assert start["boxes_left"].shape[0] > 0
    for side in ("left", "right"):
        torch.testing.assert_close(start[f"projected_boxes_{side}"], start[f"boxes_{side}"])
        torch.testing.assert_close(moved[f"boxes_{side}"], start[f"boxes_{side}"])
    width = lambda b: b[:, 2] - b[:, 0]   # noqa: E731
    grown = width(moved["projected_boxes_left"]) - width(start["boxes_left"])
    assert (grown > -1e-4).all() and (grown > 1e-2).any()   # (boxes at the image border are clipped)
    for k in ("scores", "keypoint_u", "dimensions"):
        torch.testing.assert_close(moved[k], start[k])
