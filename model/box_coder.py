"""Anchors, the six-term stereo box coder, the IoU matcher and the fg/bg sampler.

Box convention: x1 y1 x2 y2 in network-input pixels, continuous coordinates (width = x2 - x1).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

# exp() of a width/height delta is clamped here (torchvision's value): keeps early training finite
_MAX_LOG_SCALE = math.log(1000.0 / 16)


class AnchorGenerator(nn.Module):
    """One anchor size per FPN level and a few aspect ratios (h / w), centred on each feature cell.

    Args:
        sizes: anchor side (sqrt of the area) per level, network-input pixels, e.g. (32, ..., 512).
        ratios: aspect ratios h / w, e.g. (0.5, 1, 2).
        strides: feature stride per level, e.g. (4, 8, 16, 32, 64).
    """

    def __init__(self, sizes: tuple[int, ...], ratios: tuple[float, ...], strides: tuple[int, ...]) -> None:
        super().__init__()
        if len(sizes) != len(strides):
            raise ValueError("one anchor size per level is required")
        self.sizes, self.ratios, self.strides = tuple(sizes), tuple(ratios), tuple(strides)

    @property
    def num_anchors_per_location(self) -> int:
        return len(self.ratios)

    def cell_anchors(self, level: int, dtype=torch.float32, device=None) -> Tensor:
        """(A, 4) anchors centred on (0, 0) for one level."""
        ratios = torch.tensor(self.ratios, dtype=dtype, device=device)
        size = float(self.sizes[level])
        h = size * torch.sqrt(ratios)
        w = size / torch.sqrt(ratios)
        return torch.stack([-w, -h, w, h], dim=1) / 2

    def forward(self, feature_shapes: list[tuple[int, int]], dtype=torch.float32, device=None) -> list[Tensor]:
        """Per level (Hi * Wi * A, 4) anchors, ordered (y, x, a) to match the head's permute."""
        out = []
        for level, (fh, fw) in enumerate(feature_shapes):
            stride = self.strides[level]
            # centre of cell (i, j) in continuous pixel coordinates
            ys = (torch.arange(fh, dtype=dtype, device=device) + 0.5) * stride
            xs = (torch.arange(fw, dtype=dtype, device=device) + 0.5) * stride
            cy, cx = torch.meshgrid(ys, xs, indexing="ij")
            shifts = torch.stack([cx, cy, cx, cy], dim=-1).reshape(-1, 1, 4)
            out.append((shifts + self.cell_anchors(level, dtype, device)[None]).reshape(-1, 4))
        return out


class StereoBoxCoder:
    """Six stereo deltas ``[du, dw, du', dw', dv, dh]`` of a left/right GT pair from a left/right
    reference pair (anchor: the same box for both views; R-CNN: the proposal's two boxes).

    u/w of the left box from the left reference, u'/w' of the right box from the right reference,
    v/h (shared: rectified images) of the left box from the left reference. ``weights`` = (wu, wv,
    ww, wh) divide out the targets' spread (original: stds 0.1, 0.1, 0.2, 0.2 -> 10, 10, 5, 5).
    """

    def __init__(self, weights: tuple[float, float, float, float] = (10.0, 10.0, 5.0, 5.0)) -> None:
        self.weights = tuple(float(w) for w in weights)

    @staticmethod
    def _cxcywh(b: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        w = b[:, 2] - b[:, 0]
        h = b[:, 3] - b[:, 1]
        return b[:, 0] + 0.5 * w, b[:, 1] + 0.5 * h, w, h

    def encode(self, ref_left: Tensor, ref_right: Tensor, gt_left: Tensor, gt_right: Tensor) -> Tensor:
        """(N, 4) x4 -> (N, 6) deltas."""
        wu, wv, ww, wh = self.weights
        rxl, ryl, rwl, rhl = self._cxcywh(ref_left)
        rxr, _, rwr, _ = self._cxcywh(ref_right)
        gxl, gyl, gwl, ghl = self._cxcywh(gt_left)
        gxr, _, gwr, _ = self._cxcywh(gt_right)
        eps = 1e-6
        return torch.stack([
            wu * (gxl - rxl) / rwl.clamp(min=eps), ww * torch.log(gwl.clamp(min=eps) / rwl.clamp(min=eps)),
            wu * (gxr - rxr) / rwr.clamp(min=eps), ww * torch.log(gwr.clamp(min=eps) / rwr.clamp(min=eps)),
            wv * (gyl - ryl) / rhl.clamp(min=eps), wh * torch.log(ghl.clamp(min=eps) / rhl.clamp(min=eps)),
        ], dim=1)

    def decode(self, ref_left: Tensor, ref_right: Tensor, deltas: Tensor) -> tuple[Tensor, Tensor]:
        """(N, 4), (N, 4), (N, 6) -> left (N, 4), right (N, 4) boxes."""
        wu, wv, ww, wh = self.weights
        rxl, ryl, rwl, rhl = self._cxcywh(ref_left)
        rxr, _, rwr, _ = self._cxcywh(ref_right)
        xl = rxl + deltas[:, 0] / wu * rwl
        wl = rwl * torch.exp((deltas[:, 1] / ww).clamp(max=_MAX_LOG_SCALE))
        xr = rxr + deltas[:, 2] / wu * rwr
        wr = rwr * torch.exp((deltas[:, 3] / ww).clamp(max=_MAX_LOG_SCALE))
        y = ryl + deltas[:, 4] / wv * rhl
        h = rhl * torch.exp((deltas[:, 5] / wh).clamp(max=_MAX_LOG_SCALE))
        left = torch.stack([xl - 0.5 * wl, y - 0.5 * h, xl + 0.5 * wl, y + 0.5 * h], dim=1)
        right = torch.stack([xr - 0.5 * wr, y - 0.5 * h, xr + 0.5 * wr, y + 0.5 * h], dim=1)
        return left, right


class Matcher:
    """Assign each prediction (column of an (G, N) quality matrix) its best GT row.

    Returns (N,) int64: the GT index, ``BELOW_LOW`` (-1) where the best quality < ``low``,
    ``BETWEEN`` (-2) where it lies in [low, high). With ``allow_low_quality_matches``, each GT's
    best predictions are kept as matches even below ``high`` (every car gets an anchor).
    """

    BELOW_LOW = -1
    BETWEEN = -2

    def __init__(self, high: float, low: float, allow_low_quality_matches: bool = False) -> None:
        if low > high:
            raise ValueError("low must be <= high")
        self.high, self.low, self.allow_low = high, low, allow_low_quality_matches

    def __call__(self, quality: Tensor) -> Tensor:
        num_pred = quality.shape[1]
        if quality.shape[0] == 0:
            return torch.full((num_pred,), self.BELOW_LOW, dtype=torch.int64, device=quality.device)
        best, idx = quality.max(dim=0)
        matches = idx.clone()
        matches[best < self.low] = self.BELOW_LOW
        matches[(best >= self.low) & (best < self.high)] = self.BETWEEN
        if self.allow_low:
            best_per_gt = quality.max(dim=1).values
            gt_idx, pred_idx = torch.nonzero((quality == best_per_gt[:, None]) & (best_per_gt[:, None] > 0),
                                             as_tuple=True)
            matches[pred_idx] = idx[pred_idx]
        return matches


class BalancedPositiveNegativeSampler:
    """Sample ``batch_size_per_image`` elements with at most ``positive_fraction`` positives.

    ``labels``: (N,) int with 1 = positive, 0 = negative, -1 = ignore. Returns (pos_mask, neg_mask).
    """

    def __init__(self, batch_size_per_image: int, positive_fraction: float) -> None:
        self.batch_size_per_image = batch_size_per_image
        self.positive_fraction = positive_fraction

    def __call__(self, labels: Tensor, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        pos = torch.nonzero(labels >= 1).flatten()
        neg = torch.nonzero(labels == 0).flatten()
        num_pos = min(pos.numel(), int(self.batch_size_per_image * self.positive_fraction))
        num_neg = min(neg.numel(), self.batch_size_per_image - num_pos)
        perm_pos = torch.randperm(pos.numel(), generator=generator, device="cpu")[:num_pos].to(labels.device)
        perm_neg = torch.randperm(neg.numel(), generator=generator, device="cpu")[:num_neg].to(labels.device)
        pos_mask = torch.zeros_like(labels, dtype=torch.bool)
        neg_mask = torch.zeros_like(labels, dtype=torch.bool)
        pos_mask[pos[perm_pos]] = True
        neg_mask[neg[perm_neg]] = True
        return pos_mask, neg_mask
