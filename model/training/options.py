"""The options of a training run (:func:`model.training.train.train`): one dataclass, the CLI's flags one to one.

Kept apart from the loop so that the command line, the tests and bench/ build them without
reading the training code; :meth:`TrainOptions.check` refuses impossible values before any work.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from model.precision import check_precision


class TrainError(ValueError):
    """Bad training input (folder, resume state, options)."""


@dataclass(frozen=True)
class TrainOptions:
    """What a run trains for, on what, and how it reports. ``None`` means "the preset's" (or, on
    ``resume``, the checkpoint's) wherever the preset has a value.

    Length: ``iters`` or ``epochs`` (on ``resume`` the schedule's new length, an extended cosine,
    never below the checkpoint's step). ``lr``, ``batch_size``, ``optimizer``, ``flip``,
    ``input_scale`` (the resize factor), ``reference_focal_px`` (resize each camera to the focal
    length ``input_scale * reference_focal_px``: model.config) and ``box_target`` (model/targets.py) override the preset
    and are saved in the checkpoint; on ``resume`` see :func:`model.training.run_settings.resume_settings` for
    which may change. ``precision``: ``fp32`` or ``bf16`` (:mod:`model.precision`; default fp32, on
    resume the checkpoint's). Validation: every ``val_every`` iterations and at the end (None or 0:
    never) on the first ``val_limit`` frames of ``val_split``, with dense alignment if
    ``val_align``. ``cache_images`` keeps the decoded training images in memory (small datasets
    only). ``time_limit_min``: stop after the iteration that ends that many minutes after the start
    (validation included), with ``last.pt`` written there. ``threads``: torch CPU threads."""

    iters: int | None = None
    epochs: int | None = None
    resume: bool = False
    device: str | None = None
    backbone_weights: str | Path | None = None
    val_every: int | None = None
    train_split: str | Path | None = "train"
    val_split: str | Path | None = "val"
    val_limit: int | None = None
    val_align: bool = False
    lr: float | None = None
    batch_size: int | None = None
    optimizer: str | None = None
    flip: bool = True
    input_scale: float | None = None
    reference_focal_px: float | None = None
    freeze_norm: bool = False
    box_target: str | None = None
    num_workers: int = 0
    seed: int = 0
    checkpoint_every: int = 200
    log_every: int = 10
    progress: bool = True
    cache_images: bool = False
    precision: str | None = None
    time_limit_min: float | None = None
    threads: int | None = None

    def check(self) -> None:
        """:class:`TrainError` (or the precision's ``ValueError``) for a value no run can use."""
        if self.precision is not None:
            check_precision(self.precision)
        if self.time_limit_min is not None and not (math.isfinite(self.time_limit_min) and self.time_limit_min > 0):
            raise TrainError(f"--time-limit must be a positive number of minutes, got {self.time_limit_min}")
        if self.input_scale is not None and not (math.isfinite(self.input_scale) and 0.1 <= self.input_scale <= 4.0):
            raise TrainError(f"--input-scale must lie in [0.1, 4], got {self.input_scale}")
        if self.reference_focal_px is not None and not (math.isfinite(self.reference_focal_px)
                                                        and 50.0 <= self.reference_focal_px <= 20000.0):
            raise TrainError(f"--reference-focal must lie in [50, 20000] px, got {self.reference_focal_px}")
        if self.val_limit is not None and self.val_limit < 1:
            raise TrainError(f"--val-limit must be >= 1, got {self.val_limit}")
        if self.freeze_norm and not self.resume:
            raise TrainError("--freeze-norm converts a trained checkpoint: it needs --resume")

    @property
    def validation_every(self) -> int | None:
        """Iterations between validations, None for a run that never validates."""
        if self.val_every is None or self.val_every <= 0 or self.val_split is None:
            return None
        return self.val_every
