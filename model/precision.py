"""Training precision: ``fp32`` or ``bf16`` (autocast), with fp32 master weights.

``bf16`` runs the convolutions and linear layers under ``torch.autocast(dtype=torch.bfloat16)``
(AMX / AVX-512-bf16 on recent x86 CPUs, tensor cores on GPUs). The weights, the optimizer state
and the gradients stay float32 (autocast casts a copy of each weight per call), so a checkpoint
does not depend on the precision it was trained in and ``--resume`` may change it.

What stays float32 under ``bf16``, and why:

- the heads' outputs (:func:`fp32_head_outputs`): box decoding and the losses compare pixel
  coordinates of up to ~2000 px; bfloat16's 8-bit mantissa would round them by several pixels;
- RoIAlign's sample positions and its bilinear weights (``model.ops.roi_align`` casts its input);
- the losses, their uncertainty weighting and the total that is back-propagated.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import Tensor, nn

PRECISIONS = ("fp32", "bf16")


def check_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return precision


@contextlib.contextmanager
def autocast(precision: str, device_type: str) -> Iterator[None]:
    """The forward pass's context: bf16 autocast, or nothing for fp32."""
    if check_precision(precision) == "fp32":
        yield
        return
    with torch.autocast(device_type=device_type, dtype=torch.bfloat16):
        yield


def _to_fp32(value):
    if isinstance(value, Tensor):
        return value.float() if value.is_floating_point() and value.dtype != torch.float32 else value
    if isinstance(value, dict):
        return {k: _to_fp32(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_to_fp32(v) for v in value)
    return value


def _fp32_hook(_module: nn.Module, _inputs, output):
    return _to_fp32(output)


def fp32_head_outputs(model: nn.Module) -> list:
    """Forward hooks that cast the outputs of the stereo RPN head, the box head and the keypoint
    head of a ``StereoRCNN`` to float32; returns the hook handles (``.remove()`` undoes them).

    Hooks rather than casts in the heads: the eval/export graph stays exactly as it is."""
    heads = (model.stereo_rpn.head, model.roi_heads.box_head, model.roi_heads.keypoint_head)
    return [h.register_forward_hook(_fp32_hook) for h in heads]


def fp32_losses(losses: dict[str, Tensor]) -> dict[str, Tensor]:
    return {k: v.float() for k, v in losses.items()}


__all__ = ["PRECISIONS", "check_precision", "autocast", "fp32_head_outputs", "fp32_losses"]
