"""``stereo-rcnn train``: train a preset on a KITTI-layout folder (KITTI or synthetic).

Python API: :func:`train` (the CLI is a thin wrapper). Output folder ``RUN``:

- ``last.pt`` (written atomically every ``checkpoint_every`` iterations and at the end) and
  ``step_NNNNNNN.pt`` at each validation and at the end: ``torch.save`` dicts with ``model``,
  ``config`` (asdict + ``preset``), ``optimizer``, ``epoch``, ``step``, ``uncertainty``
  (``{loss name: log-variance}``), ``metrics`` (the last validation result), ``run``
  (``precision``, ``total_steps``, ``seed``), as in docs/CONTRACTS.md ("Checkpoint");
- ``log.jsonl``: ``{"type": "train", "step", "epoch", "lr", "loss", <each loss>, "it_per_s"}``
  lines, ``{"type": "val", "step", "epoch", "metrics": <geometry.eval.kitti_eval JSON>}`` lines and,
  when a resume changes a setting, ``{"type": "resume", "step", "changes": {name: [old, new]}}``.

Multi-GPU: run under ``torchrun`` (``WORLD_SIZE > 1``): the process group is initialised from the
environment, each rank reads its share of each epoch (:class:`EpochSampler`), the network and the
uncertainty weights are one DDP module (:class:`TrainingObjective`), rank 0 logs, validates and
writes checkpoints while the other ranks wait at a barrier.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from geometry.pipeline.silhouette import fit_box_silhouette_folder
from model.backbone import load_backbone_weights
from model.config import BOX_TARGETS, StereoRCNNConfig, config_from_dict, config_to_dict, get_preset, replace
from model.data.kitti import Collate, StereoKittiDataset
from model.losses import LOSS_NAMES, UncertaintyWeighting
from model.precision import PRECISIONS, autocast, check_precision, fp32_head_outputs, fp32_losses
from model.stereo_rcnn import StereoRCNN, build_model


class TrainError(ValueError):
    """Bad training input (folder, resume state, options)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="KITTI-layout folder (training/..., ImageSets/...)")
    p.add_argument("--preset", default="lite", help="tiny, lite or paper (default lite)")
    p.add_argument("--out", required=True, help="run folder for checkpoints and log.jsonl")
    length = p.add_mutually_exclusive_group()
    length.add_argument("--iters", type=int, default=None, help="train this many iterations")
    length.add_argument("--epochs", type=int, default=None, help="train this many epochs (default: preset's)")
    p.add_argument("--resume", action="store_true", help="continue from RUN/last.pt")
    p.add_argument("--device", choices=("cpu", "cuda"), default=None, help="default: cuda when available")
    p.add_argument("--backbone-weights", default=None,
                   help="ImageNet ResNet state_dict file (torchvision layout) to start the backbone from")
    p.add_argument("--val-every", type=int, default=None, help="validate every N iterations and at the end (default, or 0: never)")
    p.add_argument("--train-split", default="train", help="ImageSets name or list file (default train)")
    p.add_argument("--val-split", default="val", help="ImageSets name or list file (default val)")
    p.add_argument("--val-limit", type=int, default=None, help="validate on the first N frames only")
    p.add_argument("--lr", type=float, default=None, help="base learning rate (default: preset's)")
    p.add_argument("--batch-size", type=int, default=None, help="stereo pairs per iteration and GPU")
    p.add_argument("--optimizer", choices=("sgd", "adamw"), default=None, help="default: preset's")
    p.add_argument("--no-flip", action="store_true", help="disable stereo flip augmentation")
    p.add_argument("--input-scale", type=float, default=None, metavar="S",
                   help="resize factor of the images (presets with an input_scale; with --resume: "
                        "fine-tune the weights at another scale)")
    p.add_argument("--box-target", choices=BOX_TARGETS, default=None,
                   help="what the box head regresses: label (annotated 2D boxes), projected (the 3D "
                        "box's projection) or both (two regressors); default: preset's; with --resume: "
                        "fine-tune to another")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes (default 0)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--precision", choices=PRECISIONS, default=None,
                   help="bf16: autocast forward with float32 master weights (default fp32; on --resume "
                        "the checkpoint's)")
    p.add_argument("--checkpoint-every", type=int, default=200, help="write last.pt every N iterations")
    p.add_argument("--time-limit", type=float, default=None, metavar="MINUTES",
                   help="stop after the iteration that ends this many minutes after the start, writing "
                        "last.pt (continue with --resume): for sessions and machines lent for a fixed time")
    p.add_argument("--log-every", type=int, default=10, help="log.jsonl line every N iterations")


def run(args: argparse.Namespace) -> int:
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    summary = train(args.data, args.preset, args.out, iters=args.iters, epochs=args.epochs, resume=args.resume,
                    device=args.device, backbone_weights=args.backbone_weights, val_every=args.val_every,
                    train_split=args.train_split, val_split=args.val_split, val_limit=args.val_limit,
                    lr=args.lr, batch_size=args.batch_size, optimizer=args.optimizer, flip=not args.no_flip,
                    input_scale=args.input_scale, box_target=args.box_target, num_workers=args.workers, seed=args.seed,
                    checkpoint_every=args.checkpoint_every,
                    log_every=args.log_every, precision=args.precision, time_limit_min=args.time_limit)
    if summary.get("rank", 0) == 0:
        print(f"train: {summary['step']} iterations, last loss {summary['loss']:.4f} -> {summary['checkpoint']}")
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
    return 0


# ----------------------------------------------------------------------------------------------
def _distributed() -> tuple[int, int, int]:
    """(rank, world_size, local_rank); initialises the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, 0
    import torch.distributed as dist

    if not dist.is_initialized():
        # ranks wait at a barrier while rank 0 validates: allow for a long validation
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo", init_method="env://",
                                timeout=datetime.timedelta(hours=2))
    return dist.get_rank(), world, int(os.environ.get("LOCAL_RANK", "0"))


def _param_groups(model: torch.nn.Module, uncertainty: UncertaintyWeighting, weight_decay: float) -> list[dict]:
    decay, no_decay = [], []
    for p in model.parameters():
        if p.requires_grad:
            (decay if p.ndim > 1 else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay},
            {"params": no_decay + list(uncertainty.parameters()), "weight_decay": 0.0}]


def make_optimizer(cfg: StereoRCNNConfig, model: torch.nn.Module, uncertainty: UncertaintyWeighting
                   ) -> torch.optim.Optimizer:
    groups = _param_groups(model, uncertainty, cfg.weight_decay)
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(groups, lr=cfg.lr, momentum=cfg.momentum)
    # the fused kernel updates all tensors in one pass (a per-tensor loop is ~5 % of a lite step)
    return torch.optim.AdamW(groups, lr=cfg.lr, fused=True)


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


def lr_at(cfg: StereoRCNNConfig, step: int, total_steps: int, iters_per_epoch: int) -> float:
    """Linear warm-up, then SGD: x0.1 every ``lr_step_epochs`` epochs (paper); AdamW: cosine to 5 %."""
    warm = min(1.0, (step + 1) / max(1, cfg.warmup_iters))
    if cfg.optimizer == "sgd":
        return cfg.lr * warm * 0.1 ** (step // max(1, cfg.lr_step_epochs * iters_per_epoch))
    t = min(1.0, step / max(1, total_steps))
    return cfg.lr * warm * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t)))


def save_checkpoint(path: Path, model: StereoRCNN, cfg: StereoRCNNConfig, optimizer: torch.optim.Optimizer,
                    uncertainty: UncertaintyWeighting, epoch: int, step: int, metrics: dict,
                    run: dict | None = None) -> None:
    """Write the checkpoint dict (docs/CONTRACTS.md) atomically (a temporary file, then ``os.replace``).
    ``run``: the training options that are not in the config (``precision``, ``total_steps``,
    ``seed``), which ``--resume`` compares against."""
    # NCHW tensors, as a model built by build_model holds them (training runs channels_last)
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    ckpt = {"model": state, "config": config_to_dict(cfg), "optimizer": optimizer.state_dict(),
            "epoch": int(epoch), "step": int(step), "uncertainty": uncertainty.as_dict(), "metrics": metrics,
            "run": dict(run or {})}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(ckpt, tmp)
    os.replace(tmp, path)


class EpochSampler(torch.utils.data.Sampler):
    """This rank's share of a permutation drawn from ``(seed, epoch)`` alone, from a position on.

    The share is that of ``DistributedSampler`` (the permutation padded to a multiple of the world
    size, every ``world``-th index from ``rank``); ``set_epoch(epoch, start)`` skips the first
    ``start`` indices, so that a resumed run sees the frames the interrupted one would have seen."""

    def __init__(self, size: int, seed: int, rank: int = 0, world: int = 1) -> None:
        self.size, self.seed, self.rank, self.world = size, seed, rank, world
        self.per_rank = math.ceil(size / world)
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    def _share(self) -> list[int]:
        gen = torch.Generator().manual_seed(_step_seed(self.seed, self.epoch, -1))
        perm = torch.randperm(self.size, generator=gen).tolist()
        perm += perm[: self.per_rank * self.world - self.size]
        return perm[self.rank::self.world]

    def __iter__(self):
        return iter(self._share()[self.start:])

    def __len__(self) -> int:
        return self.per_rank - self.start


def _step_seed(seed: int, a: int, b: int) -> int:
    """A 63-bit seed from three integers (numpy's SeedSequence: no collisions between nearby tuples)."""
    return int(np.random.SeedSequence([seed & 0xFFFFFFFF, a + 1, b + 2]).generate_state(2, np.uint64)[0] >> 1)


class TrainingObjective(torch.nn.Module):
    """The network and its uncertainty weighting as one module: ``forward`` returns (total, losses),
    float32 whatever the precision (only the network runs under autocast).

    One module so that DistributedDataParallel all-reduces the log-variances' gradients along
    with the network's; the two parts stay reachable as ``.model`` and ``.uncertainty``."""

    def __init__(self, model: StereoRCNN, uncertainty: UncertaintyWeighting, precision: str = "fp32") -> None:
        super().__init__()
        self.model = model
        self.uncertainty = uncertainty
        self.precision = check_precision(precision)

    def forward(self, left: torch.Tensor, right: torch.Tensor, targets: list[dict[str, torch.Tensor]],
                generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        with autocast(self.precision, left.device.type):
            _, losses = self.model(left, right, targets, generator)
        losses = fp32_losses(losses)
        total, _weights = self.uncertainty(losses)
        return total, losses


def train_step(objective: torch.nn.Module, opt: torch.optim.Optimizer, left: torch.Tensor, right: torch.Tensor,
               targets: list[dict[str, torch.Tensor]], generator: torch.Generator | None, *,
               grad_clip: float = 0.0, clip_params=None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """One optimisation step of a :class:`TrainingObjective` (or its DDP wrapper); returns
    (total loss, losses). ``clip_params``: what ``grad_clip`` clips (default all parameters)."""
    total, losses = objective(left, right, targets, generator)
    opt.zero_grad(set_to_none=True)
    total.backward()
    if grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(clip_params if clip_params is not None else objective.parameters(), grad_clip)
    opt.step()
    return total, losses


def validate(model: StereoRCNN, cfg: StereoRCNNConfig, data: str | Path, split: str | Path, out_dir: Path, *,
             limit: int | None = None, device: str = "cpu", align: bool = False, progress: bool = False) -> dict:
    """Predict a split into ``out_dir`` and evaluate it with ``geometry.eval.kitti_eval`` (its JSON layout).

    With ``limit`` the first frames are predicted and evaluated through a list file in ``out_dir``.
    """
    from geometry.kitti.dataset import KittiFolder
    from geometry.eval.kitti_eval import evaluate_folders
    from model.predict import predict_folder

    ids = KittiFolder(data).split_ids(split)
    if limit is not None:
        ids = ids[:limit]
    out_dir.mkdir(parents=True, exist_ok=True)
    split_file = out_dir.parent / f"{out_dir.name}.split.txt"
    split_file.write_text("".join(f"{i}\n" for i in ids))
    predict_folder(model, cfg, data, out_dir, split=split_file, align=align, device=device, progress=progress)
    return evaluate_folders(data, out_dir, split_file, classes=cfg.classes)


def _headline(metrics: dict) -> dict:
    """A few numbers of the evaluation JSON for the progress bar: moderate R40 2D/3D of class 0."""
    try:
        cls = next(iter(metrics.values()))
        r40 = cls["R40"]
        return {"ap2d_mod": r40["2d@0.7"][1], "ap3d_mod": r40.get("3d@0.7", [0, 0, 0])[1]}
    except (StopIteration, KeyError, TypeError, IndexError):
        return {}


def _check_input_scale(cfg: StereoRCNNConfig, input_scale: float | None) -> None:
    if input_scale is not None and cfg.input_scale is None:
        raise TrainError(f"--input-scale: preset {cfg.name!r} resizes to a short side of {cfg.short_side} px, "
                         "not by a scale")


def resume_settings(ckpt: dict, where: Path, *, preset: str | StereoRCNNConfig, lr: float | None,
                    batch_size: int | None, optimizer: str | None, flip: bool, precision: str | None,
                    backbone_weights: str | Path | None, input_scale: float | None = None,
                    box_target: str | None = None) -> tuple[StereoRCNNConfig, str, dict]:
    """The config and precision a resumed run trains with, and what changed ``{name: [old, new]}``.

    Honoured: ``lr`` (the schedule's base), ``flip=False``, ``precision`` (master weights are
    float32 either way), ``input_scale`` (the same layers see the images larger or smaller: a
    fine-tune at another resolution; the checkpoint then records the new scale), ``box_target``
    (the box head's last layer moves to the other targets; the postprocess follows; to or from
    "both" the projected-box regressor is added as a copy of the label one, or dropped). Refused
    (:class:`TrainError`): another preset, another batch size (the
    stored step and epoch would count other iterations), another optimizer (its moments do not
    carry over), ``backbone_weights`` (they would overwrite the trained backbone)."""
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
    if backbone_weights is not None:
        raise TrainError("--resume: --backbone-weights would overwrite the trained backbone (drop it)")
    changes: dict[str, list] = {}
    if lr is not None and lr != cfg.lr:
        changes["lr"] = [cfg.lr, lr]
    if not flip and cfg.flip:
        changes["flip"] = [True, False]
    _check_input_scale(cfg, input_scale)
    if input_scale is not None and input_scale != cfg.input_scale:
        changes["input_scale"] = [cfg.input_scale, input_scale]
    if box_target is not None and box_target != cfg.box_target:
        changes["box_target"] = [cfg.box_target, box_target]
    if changes:
        cfg = replace(cfg, **{k: v[1] for k, v in changes.items()})
    # checkpoints written before --precision existed trained in float32
    before = (ckpt.get("run") or {}).get("precision", "fp32")
    precision = before if precision is None else precision
    if precision != before:
        changes["precision"] = [before, precision]
    return cfg, precision, changes


def train(data: str | Path, preset: str | StereoRCNNConfig, out: str | Path, *, iters: int | None = None,
          epochs: int | None = None, resume: bool = False, device: str | None = None,
          backbone_weights: str | Path | None = None, val_every: int | None = None,
          train_split: str | Path | None = "train", val_split: str | Path | None = "val",
          val_limit: int | None = None, val_align: bool = False, lr: float | None = None,
          batch_size: int | None = None, optimizer: str | None = None, flip: bool = True,
          input_scale: float | None = None, box_target: str | None = None, num_workers: int = 0, seed: int = 0, checkpoint_every: int = 200,
          log_every: int = 10,
          progress: bool = True, cache_images: bool = False, precision: str | None = None,
          time_limit_min: float | None = None) -> dict:
    """Train and return ``{"step", "epoch", "loss", "losses", "metrics", "checkpoint", "rank",
    "it_per_s", "stopped"}``. ``preset`` is a preset name or a config; CLI-style overrides (``lr``,
    ``batch_size``, ``optimizer``, ``flip``) are applied on top and saved in the checkpoint.
    ``input_scale`` replaces the preset's (or the checkpoint's) resize factor, ``box_target`` its
    box targets (model/targets.py).
    ``cache_images`` keeps the decoded training images in memory (small datasets only).
    ``precision``: ``fp32`` or ``bf16`` (see :mod:`model.precision`; default fp32, on resume the
    checkpoint's). On ``resume`` see :func:`resume_settings` for which options may change;
    ``iters``/``epochs`` set the schedule's new length (an extended cosine), never below the
    checkpoint's step. ``time_limit_min``: stop after the iteration that ends that many minutes
    after the start (validation included), with ``last.pt`` written there; the summary's
    ``stopped`` then says so (else None)."""
    if precision is not None:
        check_precision(precision)
    if time_limit_min is not None and not (math.isfinite(time_limit_min) and time_limit_min > 0):
        raise TrainError(f"--time-limit must be a positive number of minutes, got {time_limit_min}")
    if input_scale is not None and not (math.isfinite(input_scale) and 0.1 <= input_scale <= 4.0):
        raise TrainError(f"--input-scale must lie in [0.1, 4], got {input_scale}")
    rank, world, local_rank = _distributed()
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise TrainError("--device cuda: no CUDA device available")
    dev = torch.device(f"cuda:{local_rank}" if device == "cuda" else "cpu")
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    last_path = out / "last.pt"
    ckpt = None
    resume_changes: dict[str, list] = {}
    if resume:
        if not last_path.is_file():
            raise TrainError(f"--resume: {last_path} does not exist")
        ckpt = torch.load(last_path, map_location="cpu", weights_only=False)
        cfg, precision, resume_changes = resume_settings(
            ckpt, last_path, preset=preset, lr=lr, batch_size=batch_size, optimizer=optimizer, flip=flip,
            precision=precision, backbone_weights=backbone_weights, input_scale=input_scale,
            box_target=box_target)
    else:
        precision = precision or "fp32"
        cfg = get_preset(preset) if isinstance(preset, str) else preset
        changes = {k: v for k, v in (("lr", lr), ("batch_size", batch_size), ("optimizer", optimizer),
                                     ("box_target", box_target)) if v is not None}
        if not flip:
            changes["flip"] = False
        _check_input_scale(cfg, input_scale)
        if input_scale is not None:
            changes["input_scale"] = input_scale
        if changes:
            cfg = replace(cfg, **changes)
    if cfg.batch_size < 1 or (iters is not None and iters < 1) or (epochs is not None and epochs < 1):
        raise TrainError("batch size, --iters and --epochs must be positive")

    if val_every is not None and val_every <= 0:
        val_every = None
    if val_every is not None and val_split is not None:
        from geometry.kitti.dataset import KittiFolder

        # fail before training, not after it: an empty validation split would only be found at the end
        if not KittiFolder(data).split_ids(val_split):
            raise TrainError(f"validation split {val_split!r} of {data} has no frames "
                             "(pass another --val-split, or --val-every 0 to train without validation)")

    if cfg.box_silhouette is None:
        # measured once per run on its training labels and kept in the config (checkpoints, ONNX):
        # the geometry maps predicted label-style boxes to projected 3D boxes with it
        silhouette, counts = fit_box_silhouette_folder(data, train_split, cfg.classes, progress=progress and rank == 0)
        cfg = replace(cfg, box_silhouette=tuple(tuple(round(float(v), 5) for v in row) for row in silhouette))
        if rank == 0:
            print("train: box silhouette (left, top, right, bottom) " + ", ".join(
                f"{c}: {list(row)} from {n} labels" for c, row, n in zip(cfg.classes, cfg.box_silhouette, counts)),
                file=sys.stderr)

    torch.manual_seed(seed + rank)
    dataset = StereoKittiDataset(data, train_split, cfg, train=True, seed=seed, cache=cache_images)
    sampler = EpochSampler(len(dataset), seed, rank, world)
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=cfg.batch_size, sampler=sampler, num_workers=num_workers,
        collate_fn=Collate(cfg.pad_multiple), drop_last=False, persistent_workers=False)
    iters_per_epoch = math.ceil(sampler.per_rank / cfg.batch_size)
    total_steps = iters if iters is not None else (epochs if epochs is not None else cfg.epochs) * iters_per_epoch
    if ckpt is not None:
        if total_steps < int(ckpt["step"]):
            raise TrainError(f"--resume: {last_path} is at step {int(ckpt['step'])}, past the {total_steps} "
                             "iterations asked for (pass a larger --iters/--epochs)")
        before = (ckpt.get("run") or {}).get("total_steps")
        if before is not None and before != total_steps:
            resume_changes["total_steps"] = [before, total_steps]
    run_info = {"precision": precision, "total_steps": total_steps, "seed": seed}

    model = build_model(cfg)
    if backbone_weights is not None and ckpt is None:
        load_backbone_weights(model.backbone, backbone_weights)
    uncertainty = UncertaintyWeighting(LOSS_NAMES)
    head_change = None
    if ckpt is not None:
        head_change = load_weights(model, ckpt["model"])
    # NHWC: the layout oneDNN's convolutions work in (NCHW activations are reordered per call)
    model.to(dev, memory_format=torch.channels_last).train()
    uncertainty.to(dev)
    if precision != "fp32":
        fp32_head_outputs(model)
    objective = TrainingObjective(model, uncertainty, precision)
    opt = make_optimizer(cfg, model, uncertainty)
    step, epoch, metrics = 0, 0, {}
    if ckpt is not None:
        if ckpt.get("optimizer") is not None and head_change is None:
            load_optimizer_state(opt, ckpt["optimizer"])
        elif head_change is not None and rank == 0:
            print("train: the box head's projected-box regressor was added (a copy of the label one) or "
                  "dropped; the optimizer starts afresh", file=sys.stderr)
        elif rank == 0:  # a weights-only checkpoint (scripts/slim_checkpoint.py): moments start at zero
            print(f"train: {last_path} has no optimizer state; the optimizer starts afresh", file=sys.stderr)
        with torch.no_grad():
            uncertainty.log_vars.copy_(torch.tensor(
                resumed_log_vars(uncertainty.names, ckpt["uncertainty"], head_change == "added")))
        step, epoch, metrics = int(ckpt["step"]), int(ckpt["epoch"]), dict(ckpt.get("metrics") or {})
    net: torch.nn.Module = objective
    if world > 1:
        import torch.distributed as dist

        # the whole objective: the log-variances' gradients are all-reduced with the network's
        net = torch.nn.parallel.DistributedDataParallel(
            objective, device_ids=[dev.index] if dev.type == "cuda" else None)
    sample_gen = torch.Generator()

    log = open(out / "log.jsonl", "a") if rank == 0 else None
    if log is not None and resume_changes:
        log.write(json.dumps({"type": "resume", "step": step, "changes": resume_changes}) + "\n")
        log.flush()
        tqdm.write("train --resume: " + ", ".join(f"{k} {a} -> {b}" for k, (a, b) in resume_changes.items()),
                   file=sys.stderr)
    bar = tqdm(total=total_steps, initial=step, desc=f"train {cfg.name}", unit="it",
               disable=not progress or rank != 0)
    last_losses: dict[str, float] = {}
    last_total = float("nan")
    t_start, step_start = time.perf_counter(), step
    it_per_s = 0.0
    stopped = None
    try:
        while step < total_steps:
            dataset.set_epoch(epoch)
            # a resumed run starts where the interrupted one was in its epoch
            done = step - epoch * iters_per_epoch
            sampler.set_epoch(epoch, done * cfg.batch_size if 0 < done < iters_per_epoch else 0)
            for left, right, targets, _ in loader:
                if step >= total_steps:
                    break
                # the anchor/RoI sampling of a step depends on (seed, rank, step) only, so a resumed
                # run draws what the interrupted one would have drawn
                sample_gen.manual_seed(_step_seed(seed, rank, step))
                for g in opt.param_groups:
                    g["lr"] = lr_at(cfg, step, total_steps, iters_per_epoch)
                targets = [{k: v.to(dev) for k, v in t.items()} for t in targets]
                total, losses = train_step(net, opt, left.to(dev), right.to(dev), targets, sample_gen,
                                           grad_clip=cfg.grad_clip, clip_params=model.parameters())
                step += 1
                last_total = float(total.detach())
                last_losses = {k: float(v.detach()) for k, v in losses.items()}
                it_per_s = (step - step_start) / max(1e-9, time.perf_counter() - t_start)
                bar.update(1)
                do_val = val_every is not None and val_split is not None and (
                    step % val_every == 0 or step == total_steps)
                if rank == 0:
                    bar.set_postfix(loss=f"{last_total:.3f}", **_headline(metrics))
                    if step % log_every == 0 or step == total_steps:
                        log.write(json.dumps({"type": "train", "step": step, "epoch": epoch,
                                              "lr": opt.param_groups[0]["lr"], "loss": last_total,
                                              **last_losses, "it_per_s": it_per_s}) + "\n")
                        log.flush()
                    if do_val:
                        metrics = validate(model, cfg, data, val_split, out / f"val_{step:07d}", limit=val_limit,
                                           device=str(dev), align=val_align)
                        log.write(json.dumps({"type": "val", "step": step, "epoch": epoch, "metrics": metrics}) + "\n")
                        log.flush()
                        model.train()
                        save_checkpoint(out / f"step_{step:07d}.pt", model, cfg, opt, uncertainty, epoch, step,
                                        metrics, run_info)
                    if step % checkpoint_every == 0:
                        save_checkpoint(last_path, model, cfg, opt, uncertainty, epoch, step, metrics, run_info)
                if do_val and world > 1:
                    dist.barrier()  # the other ranks wait for rank 0's validation instead of racing ahead
                if time_limit_min is not None and step < total_steps and _out_of_time(
                        time.perf_counter() - t_start >= 60.0 * time_limit_min, world, dev):
                    stopped = f"time limit of {time_limit_min:g} min reached at step {step} of {total_steps}"
                    break
            else:
                epoch += 1
                continue
            break
        if rank == 0:
            save_checkpoint(last_path, model, cfg, opt, uncertainty, epoch, step, metrics, run_info)
            if not (out / f"step_{step:07d}.pt").exists():
                save_checkpoint(out / f"step_{step:07d}.pt", model, cfg, opt, uncertainty, epoch, step, metrics,
                                run_info)
    finally:
        bar.close()
        if log is not None:
            log.close()
    if stopped is not None and rank == 0:
        print(f"train: {stopped}; continue with --resume", file=sys.stderr)
    return {"step": step, "epoch": epoch, "loss": last_total, "losses": last_losses, "metrics": metrics,
            "checkpoint": str(last_path), "rank": rank, "it_per_s": it_per_s, "stopped": stopped}


def _out_of_time(local: bool, world: int, dev: torch.device) -> bool:
    """Whether to stop now: rank 0's clock decides for every rank, so that all stop at one step
    (a rank that left alone would hang the others in the next all-reduce)."""
    if world == 1:
        return local
    import torch.distributed as dist

    flag = torch.tensor([float(local)], device=dev)
    dist.broadcast(flag, src=0)
    return bool(flag.item())
