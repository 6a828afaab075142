"""model.ops: RoIAlign and NMS custom ops against brute-force references on hand-made inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model.ops import nms, roi_align


def _bilinear_reference(fmap: np.ndarray, y: float, x: float) -> np.ndarray:
    """ONNX RoiAlign's bilinear sample of a (C, H, W) map at one point, written out by hand."""
    _, height, width = fmap.shape
    if y < -1.0 or y > height or x < -1.0 or x > width:
        return np.zeros(fmap.shape[0])
    y, x = max(y, 0.0), max(x, 0.0)
    y_low, x_low = int(math.floor(y)), int(math.floor(x))
    if y_low >= height - 1:
        y_low = y_high = height - 1
        y = float(y_low)
    else:
        y_high = y_low + 1
    if x_low >= width - 1:
        x_low = x_high = width - 1
        x = float(x_low)
    else:
        x_high = x_low + 1
    ly, lx = y - y_low, x - x_low
    return ((1 - ly) * (1 - lx) * fmap[:, y_low, x_low] + (1 - ly) * lx * fmap[:, y_low, x_high]
            + ly * (1 - lx) * fmap[:, y_high, x_low] + ly * lx * fmap[:, y_high, x_high])


def _roi_align_reference(features: np.ndarray, rois: np.ndarray, out_h: int, out_w: int,
                         scale: float, ratio: int, aligned: bool) -> np.ndarray:
    """Per-bin, per-sample loops: the definition, not the vectorised implementation."""
    out = np.zeros((len(rois), features.shape[1], out_h, out_w))
    offset = 0.5 if aligned else 0.0
    for k, (b, x1, y1, x2, y2) in enumerate(rois):
        sx, sy = x1 * scale - offset, y1 * scale - offset
        rw, rh = x2 * scale - offset - sx, y2 * scale - offset - sy
        if not aligned:
            rw, rh = max(rw, 1.0), max(rh, 1.0)
        bw, bh = rw / out_w, rh / out_h
        for ph in range(out_h):
            for pw in range(out_w):
                acc = np.zeros(features.shape[1])
                for iy in range(ratio):
                    for ix in range(ratio):
                        y = sy + ph * bh + (iy + 0.5) * bh / ratio
                        x = sx + pw * bw + (ix + 0.5) * bw / ratio
                        acc += _bilinear_reference(features[int(b)], y, x)
                out[k, :, ph, pw] = acc / (ratio * ratio)
    return out


def _hand_made_rois() -> np.ndarray:
    return np.array([
        [0, 2.0, 3.0, 20.0, 14.0],     # inside
        [0, -6.0, -3.0, 9.0, 7.0],     # over the top-left border
        [0, 25.0, 10.0, 40.0, 30.0],   # over the bottom-right border (map is 32x24 px input)
        [0, 5.0, 5.0, 5.5, 5.2],       # tiny
        [0, 50.0, 50.0, 60.0, 60.0],   # fully outside: zeros
    ], dtype=np.float32)


@pytest.mark.parametrize("aligned", [True, False])
def test_roi_align_matches_bruteforce_reference(aligned: bool) -> None:
    gen = torch.Generator().manual_seed(0)
    features = torch.randn(1, 3, 12, 16, generator=gen)  # stride 2 over a 24x32 px image
    rois = torch.from_numpy(_hand_made_rois())
    got = roi_align(features, rois, (3, 4), 0.5, 2, aligned=aligned)
    want = _roi_align_reference(features.numpy(), rois.numpy(), 3, 4, 0.5, 2, aligned)
    assert got.shape == (5, 3, 3, 4)
    np.testing.assert_allclose(got.numpy(), want, atol=2e-5)
    assert np.all(got[4].numpy() == 0.0)


def test_roi_align_uses_each_rois_batch_image() -> None:
    gen = torch.Generator().manual_seed(1)
    features = torch.randn(2, 2, 8, 8, generator=gen)
    rois = torch.tensor([[1, 1.0, 1.0, 6.0, 5.0], [0, 1.0, 1.0, 6.0, 5.0]])
    got = roi_align(features, rois, 2, 1.0, 3)
    want = _roi_align_reference(features.numpy(), rois.numpy(), 2, 2, 1.0, 3, True)
    np.testing.assert_allclose(got.numpy(), want, atol=2e-5)
    assert not torch.allclose(got[0], got[1])


def test_roi_align_zero_rois_forward_and_backward() -> None:
    features = torch.randn(1, 4, 10, 10, requires_grad=True)
    out = roi_align(features, torch.zeros(0, 5), 7, 0.25, 2)
    assert out.shape == (0, 4, 7, 7)
    out.sum().backward()
    assert features.grad is not None and torch.all(features.grad == 0)


def test_roi_align_gradcheck() -> None:
    gen = torch.Generator().manual_seed(2)
    features = torch.randn(1, 2, 5, 6, dtype=torch.float64, generator=gen, requires_grad=True)
    rois = torch.tensor([[0, 0.7, 0.3, 4.1, 3.9], [0, -1.2, 2.0, 3.3, 6.5]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda f: roi_align(f, rois, (2, 3), 1.0, 2), (features,))


def test_roi_align_gradient_lands_where_sampled() -> None:
    features = torch.zeros(1, 1, 10, 10, requires_grad=True)
    roi_align(features, torch.tensor([[0, 0.5, 0.5, 3.5, 3.5]]), 1, 1.0, 1).sum().backward()
    # one sample at the RoI centre (2.0 - 0.5 = 1.5, 1.5): four neighbours of weight 1/4
    grad = features.grad[0, 0]
    assert torch.allclose(grad[1:3, 1:3], torch.full((2, 2), 0.25))
    assert grad.sum().item() == pytest.approx(1.0)


def test_roi_align_opcheck() -> None:
    features = torch.randn(1, 3, 8, 9, requires_grad=True)
    rois = torch.tensor([[0, 1.0, 1.0, 10.0, 12.0], [0, 0.0, 3.0, 4.0, 5.0]])
    torch.library.opcheck(torch.ops.stereo_rcnn.roi_align.default, (features, rois, 2, 2, 0.5, 2, True))
    torch.library.opcheck(torch.ops.stereo_rcnn.roi_align.default,
                          (features, torch.zeros(0, 5), 2, 2, 0.5, 2, True))


def test_roi_align_rejects_bad_input() -> None:
    with pytest.raises(ValueError):
        roi_align(torch.zeros(1, 1, 4, 4), torch.zeros(3, 4), 2, 1.0, 2)
    with pytest.raises(ValueError):
        roi_align(torch.zeros(1, 1, 4, 4), torch.zeros(3, 5), 2, 1.0, 0)


# ------------------------------------------------------------------------------------------------

BOXES = torch.tensor([
    [0.0, 0.0, 10.0, 10.0],    # 0
    [1.0, 1.0, 11.0, 11.0],    # 1: IoU 0.68 with 0
    [20.0, 20.0, 30.0, 30.0],  # 2: apart
    [0.0, 0.0, 10.0, 5.0],     # 3: IoU 0.5 with 0
    [21.0, 20.0, 31.0, 30.0],  # 4: IoU 0.82 with 2
])
SCORES = torch.tensor([0.9, 0.95, 0.3, 0.8, 0.6])


def test_nms_greedy_suppression() -> None:
    keep = nms(BOXES, SCORES, 0.6, 0.0, 100)
    assert keep.dtype == torch.int64
    # 1 (0.95) suppresses 0 (IoU 0.68); 3 survives 1 (IoU 0.32); 4 suppresses 2 (IoU 0.82)
    assert keep.tolist() == [1, 3, 4]
    assert nms(BOXES, SCORES, 0.3, 0.0, 100).tolist() == [1, 4]


def test_nms_score_threshold_and_max_count() -> None:
    assert nms(BOXES, SCORES, 0.6, 0.8, 100).tolist() == [1]        # score must be > 0.8
    assert nms(BOXES, SCORES, 0.6, 0.7, 100).tolist() == [1, 3]
    assert nms(BOXES, SCORES, 0.6, 0.0, 2).tolist() == [1, 3]
    assert nms(BOXES, SCORES, 0.6, 0.0, 0).tolist() == []


def test_nms_empty_and_all_below_threshold() -> None:
    keep = nms(torch.zeros(0, 4), torch.zeros(0), 0.5, 0.0, 10)
    assert keep.shape == (0,) and keep.dtype == torch.int64
    assert nms(BOXES, SCORES, 0.5, 0.99, 10).shape == (0,)


def test_nms_matches_bruteforce_on_random_boxes() -> None:
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 50, (60, 2))
    wh = rng.uniform(5, 20, (60, 2))
    boxes = np.concatenate([xy, xy + wh], axis=1).astype(np.float32)
    scores = rng.uniform(0, 1, 60).astype(np.float32)
    want = []
    for i in np.argsort(-scores, kind="stable"):
        if scores[i] <= 0.2:
            continue
        ok = True
        for j in want:
            iw = max(0.0, min(boxes[i, 2], boxes[j, 2]) - max(boxes[i, 0], boxes[j, 0]))
            ih = max(0.0, min(boxes[i, 3], boxes[j, 3]) - max(boxes[i, 1], boxes[j, 1]))
            inter = iw * ih
            union = np.prod(boxes[i, 2:] - boxes[i, :2]) + np.prod(boxes[j, 2:] - boxes[j, :2]) - inter
            if inter / union > 0.3:
                ok = False
                break
        if ok:
            want.append(int(i))
    got = nms(torch.from_numpy(boxes), torch.from_numpy(scores), 0.3, 0.2, 1000)
    assert got.tolist() == want


def test_nms_opcheck() -> None:
    torch.library.opcheck(torch.ops.stereo_rcnn.nms.default, (BOXES, SCORES, 0.5, 0.1, 10))
    torch.library.opcheck(torch.ops.stereo_rcnn.nms.default, (torch.zeros(0, 4), torch.zeros(0), 0.5, 0.1, 10))


def _greedy_one_by_one(boxes: np.ndarray, scores: np.ndarray, iou: float, score_thr: float) -> list[int]:
    """The one-box-at-a-time greedy NMS in float64 (the op's definition), no blocks."""
    order = [int(i) for i in np.argsort(-scores, kind="stable") if scores[i] > score_thr]
    b = boxes.astype(np.float64)
    x1, x2 = np.minimum(b[:, 0], b[:, 2]), np.maximum(b[:, 0], b[:, 2])
    y1, y2 = np.minimum(b[:, 1], b[:, 3]), np.maximum(b[:, 1], b[:, 3])
    area = (x2 - x1) * (y2 - y1)
    kept: list[int] = []
    for i in order:
        ok = True
        for j in kept:
            iw = min(x2[i], x2[j]) - max(x1[i], x1[j])
            ih = min(y2[i], y2[j]) - max(y1[i], y1[j])
            inter = iw * ih if iw > 0 and ih > 0 else 0.0
            union = area[i] + area[j] - inter
            if inter > 0 and area[i] > 0 and area[j] > 0 and union > 0 and inter / union > iou:
                ok = False
                break
        if ok:
            kept.append(i)
    return kept


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nms_is_exact_across_blocks_with_ties_and_duplicates(seed) -> None:
    # 700 boxes: several 256-box blocks; a coarse grid makes exact duplicates, equal IoUs and
    # equal scores, where a blocked or vectorised NMS would first disagree with the greedy one
    rng = np.random.default_rng(seed)
    xy = np.round(rng.uniform(0, 200, (700, 2)) / 4) * 4
    wh = np.round(rng.uniform(4, 60, (700, 2)) / 4) * 4
    boxes = np.concatenate([xy, xy + wh], axis=1).astype(np.float32)
    boxes[::50, 2:] = boxes[::50, :2]                    # some zero-area boxes
    scores = (np.round(rng.uniform(0, 1, 700) * 20) / 20).astype(np.float32)
    for iou in (0.3, 0.7):
        want = _greedy_one_by_one(boxes, scores, np.float32(iou), np.float32(0.1))
        got = nms(torch.from_numpy(boxes), torch.from_numpy(scores), iou, 0.1, 10_000)
        assert got.tolist() == want
        assert nms(torch.from_numpy(boxes), torch.from_numpy(scores), iou, 0.1, 300).tolist() == want[:300]


def test_roi_align_under_bf16_autocast_is_fp32_and_differentiable() -> None:
    torch.manual_seed(0)
    feats = torch.randn(1, 8, 40, 60, requires_grad=True)
    rois = torch.tensor([[0.0, 10.0, 12.0, 90.0, 70.0], [0.0, 150.0, 40.0, 230.0, 150.0]])
    want = roi_align(feats, rois, 7, 0.25, 2, True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = roi_align(feats.to(torch.bfloat16), rois, 7, 0.25, 2, True)  # bf16, as a conv's output
    assert got.dtype == torch.float32
    # only the features' bfloat16 rounding differs (sample positions are float32)
    assert torch.allclose(got, want, atol=0.03, rtol=0.01)
    (got * torch.randn_like(got)).sum().backward()
    assert feats.grad is not None and feats.grad.dtype == torch.float32 and torch.isfinite(feats.grad).all()
