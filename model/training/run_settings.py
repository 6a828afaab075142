"""The settings a training run starts from, and a resumed run's state.

A new run trains a preset with the options on top (:func:`new_run_settings`); ``--resume``
continues a checkpoint's config with what may change (:func:`resume_settings`) and restores its
weights (:func:`load_weights`), the loss weights (:func:`resumed_log_vars`) and the optimizer's
moments (:func:`load_optimizer_state`).
"""

from __future__ import annotations

from pathlib import Path

import torch

from model.config import StereoRCNNConfig, config_from_dict, get_preset, replace
from model.training.options import TrainError, TrainOptions


def check_input_scale(cfg: StereoRCNNConfig, input_scale: float | None, reference_focal_px: float | None = None
                      ) -> None:
    """An ``input_scale`` or a reference focal length only for a preset that resizes by a scale (not
    to a fixed short side)."""
    for flag, value in (("--input-scale", input_scale), ("--reference-focal", reference_focal_px)):
        if value is not None and cfg.input_scale is None:
            raise TrainError(f"{flag}: preset {cfg.name!r} resizes to a short side of {cfg.short_side} px, "
                             "not by a scale")


def new_run_settings(preset: str | StereoRCNNConfig, options: TrainOptions) -> tuple[StereoRCNNConfig, str]:
    """The config and precision of a new run: the preset with the options that override it."""
    cfg = get_preset(preset) if isinstance(preset, str) else preset
    changes = {k: v for k, v in (("lr", options.lr), ("batch_size", options.batch_size),
                                 ("optimizer", options.optimizer), ("box_target", options.box_target))
               if v is not None}
    if not options.flip:
        changes["flip"] = False
    check_input_scale(cfg, options.input_scale, options.reference_focal_px)
    if options.input_scale is not None:
        changes["input_scale"] = options.input_scale
    if options.reference_focal_px is not None:
        changes["reference_focal_px"] = options.reference_focal_px
    if changes:
        cfg = replace(cfg, **changes)
    return cfg, options.precision or "fp32"


def resume_settings(ckpt: dict, where: Path, preset: str | StereoRCNNConfig, options: TrainOptions
                    ) -> tuple[StereoRCNNConfig, str, dict]:
    """The config and precision a resumed run trains with, and what changed ``{name: [old, new]}``.

    Honoured: ``lr`` (the schedule's base), ``flip=False``, ``precision`` (master weights are
    float32 either way), ``input_scale`` (the same layers see the images larger or smaller: a
    fine-tune at another resolution; the checkpoint then records the new scale),
    ``reference_focal_px`` (from then on each camera is resized by its focal length),
    ``freeze_norm`` (``norm`` "gn" -> "affine"; the weights are converted by
    :func:`model.freeze_norm.freeze_checkpoint_norms`), ``box_target``
    (the box head's last layer moves to the other targets; the postprocess follows; to or from
    "both" the projected-box regressor is added as a copy of the label one, or dropped). Refused
    (:class:`TrainError`): another preset, another batch size (the
    stored step and epoch would count other iterations), another optimizer (its moments do not
    carry over), ``backbone_weights`` (they would overwrite the trained backbone)."""
    lr, batch_size, optimizer, flip = options.lr, options.batch_size, options.optimizer, options.flip
    input_scale, box_target, precision = options.input_scale, options.box_target, options.precision
    cfg = config_from_dict(ckpt["config"])
    name = preset if isinstance(preset, str) else preset.name
    if name != cfg.name:
        raise TrainError(f"--resume: {where} was trained with preset {cfg.name!r}, not {name!r}")
    if batch_size is not None and batch_size != cfg.batch_size:
        raise TrainError(f"--resume: {where} was trained with --batch-size {cfg.batch_size}; another batch size "
                         "would change what its step and epoch count (start a new run)")
    if optimizer is not None and optimizer != cfg.optimizer:
        raise TrainError(f"--resume: {where} was trained with --optimizer {cfg.optimizer}; "
                         f"its state cannot continue as {optimizer} (start a new run)")
    if options.backbone_weights is not None:
        raise TrainError("--resume: --backbone-weights would overwrite the trained backbone (drop it)")
    if options.freeze_norm and cfg.norm != "gn":
        raise TrainError(f"--freeze-norm: {where} has norm {cfg.norm!r}; only GroupNorm ('gn') checkpoints are frozen")
    changes: dict[str, list] = {}
    if lr is not None and lr != cfg.lr:
        changes["lr"] = [cfg.lr, lr]
    if not flip and cfg.flip:
        changes["flip"] = [True, False]
    check_input_scale(cfg, input_scale, options.reference_focal_px)
    if input_scale is not None and input_scale != cfg.input_scale:
        changes["input_scale"] = [cfg.input_scale, input_scale]
    focal = options.reference_focal_px
    if focal is not None and focal != cfg.reference_focal_px:
        changes["reference_focal_px"] = [cfg.reference_focal_px, focal]
    if box_target is not None and box_target != cfg.box_target:
        changes["box_target"] = [cfg.box_target, box_target]
    if options.freeze_norm:
        changes["norm"] = [cfg.norm, "affine"]
    if changes:
        cfg = replace(cfg, **{k: v[1] for k, v in changes.items()})
    # checkpoints written before --precision existed trained in float32
    before = (ckpt.get("run") or {}).get("precision", "fp32")
    precision = before if precision is None else precision
    if precision != before:
        changes["precision"] = [before, precision]
    return cfg, precision, changes


def load_optimizer_state(opt: torch.optim.Optimizer, state: dict) -> None:
    """``opt.load_state_dict(state)`` that keeps this optimizer's kernel choice (``fused``,
    ``foreach``: a checkpoint's groups carry the writer's) and lays each state tensor out like its
    parameter (a checkpoint written before ``channels_last`` holds NCHW moments)."""
    kernel = [{k: g[k] for k in ("fused", "foreach") if k in g} for g in opt.param_groups]
    opt.load_state_dict(state)
    for group, flags in zip(opt.param_groups, kernel):
        group.update(flags)
        for p in group["params"]:
            for key, value in opt.state.get(p, {}).items():
                if torch.is_tensor(value) and value.shape == p.shape and value.stride() != p.stride():
                    opt.state[p][key] = torch.empty_like(p, dtype=value.dtype).copy_(value)


# a loss that a resumed run may add, and the existing loss whose learned weight it starts from
MIRRORED_LOSS = {"rcnn_box_projected": "rcnn_box"}
PROJECTED_REGRESSOR = "roi_heads.box_head.projected_pred."


def resumed_log_vars(names: tuple[str, ...], stored: dict[str, float], regressor_added: bool) -> list[float]:
    """The uncertainty log-variances a resumed run starts from: the checkpoint's, except that a
    loss whose head was just added (``regressor_added``) takes the value of the loss it mirrors
    (``MIRRORED_LOSS``) even where the checkpoint stores one (an untrained 0 from a run without
    that head); a name the checkpoint lacks starts at 0."""
    return [float(stored.get(MIRRORED_LOSS.get(n, n) if regressor_added else n, 0.0)) for n in names]


def load_weights(model: torch.nn.Module, state: dict) -> str | None:
    """``model.load_state_dict(state)``, where the box head's projected-box regressor may be new
    (``box_target`` changed to "both": it starts as a copy of the label regressor) or dropped
    (changed from "both"). Returns "added" or "dropped" where it was (the optimizer's state then no
    longer fits), else None. Any other mismatch raises."""
    result = model.load_state_dict(state, strict=False)
    missing = [k for k in result.missing_keys if not k.startswith(PROJECTED_REGRESSOR)]
    unexpected = [k for k in result.unexpected_keys if not k.startswith(PROJECTED_REGRESSOR)]
    if missing or unexpected:
        raise TrainError(f"the checkpoint's weights do not fit this network: missing {missing[:4]}, "
                         f"unexpected {unexpected[:4]}")
    if result.missing_keys:
        model.roi_heads.box_head.init_projected_from_label_boxes()
        return "added"
    return "dropped" if result.unexpected_keys else None
