"""Multi-task weighting with learned uncertainties (Kendall, Gal, Cipolla 2018).

``total = sum_i L_i * exp(-s_i) + s_i`` with one learned log-variance ``s_i`` per task. The
weights live outside the network (``UncertaintyWeighting``), so that they are saved in the
checkpoint's ``uncertainty`` entry and never reach the exported graph.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

LOSS_NAMES = ("rpn_cls", "rpn_box", "rcnn_cls", "rcnn_box", "viewpoint", "dimensions", "keypoints",
              "rcnn_box_projected")


class UncertaintyWeighting(nn.Module):
    """One log-variance per loss name, initialised at 0 (weight 1).

    ``forward(losses)`` -> (total scalar, per-task weights dict ``exp(-s_i)`` as floats-in-tensors).
    Losses absent from ``names`` raise ``KeyError``: a new loss must be registered explicitly.
    """

    def __init__(self, names: tuple[str, ...] = LOSS_NAMES) -> None:
        super().__init__()
        self.names = tuple(names)
        self.log_vars = nn.Parameter(torch.zeros(len(self.names)))

    def forward(self, losses: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        total = self.log_vars.new_zeros(())
        weights = {}
        for name, value in losses.items():
            s = self.log_vars[self.names.index(name)]
            total = total + value * torch.exp(-s) + s
            weights[name] = torch.exp(-s).detach()
        return total, weights

    def as_dict(self) -> dict[str, float]:
        """Plain ``{name: s_i}`` (the checkpoint's ``uncertainty`` entry is the state_dict)."""
        return {n: float(v) for n, v in zip(self.names, self.log_vars.detach().cpu())}
