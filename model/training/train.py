"""``stereo-rcnn train``: train a preset on a KITTI-layout folder (KITTI or synthetic).

Python API: :func:`train` with a :class:`model.training.options.TrainOptions` (the command line,
``stereo_rcnn/commands/train.py``, builds one from its flags). Output folder ``RUN``:

- ``last.pt`` (written atomically every ``checkpoint_every`` iterations and at the end) and
  ``step_NNNNNNN.pt`` at each validation and at the end: checkpoint dicts
  (:func:`model.checkpoint.training_checkpoint`) with ``model``, ``config`` (asdict + ``preset``),
  ``optimizer``, ``epoch``, ``step``, ``uncertainty`` (``{loss name: log-variance}``), ``metrics``
  (the last validation result), ``run`` (``precision``, ``total_steps``, ``seed``), as in
  docs/CONTRACTS.md ("Checkpoint");
- ``log.jsonl``: ``{"type": "train", "step", "epoch", "lr", "loss", <each loss>, "it_per_s"}``
  lines, ``{"type": "val", "step", "epoch", "metrics": <geometry.eval.kitti_eval JSON>}`` lines and,
  when a resume changes a setting, ``{"type": "resume", "step", "changes": {name: [old, new]}}``.

Multi-GPU: run under ``torchrun`` (``WORLD_SIZE > 1``): the process group is initialised from the
environment, each rank reads its share of each epoch (:class:`EpochSampler`), the network and the
uncertainty weights are one DDP module (:class:`TrainingObjective`), rank 0 logs, validates and
writes checkpoints while the other ranks wait at a barrier.
"""

from __future__ import annotations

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

from geometry.kitti.dataset import KittiFolder, select_frames
from geometry.pipeline.silhouette import fit_box_silhouette_folder
from model.backbone import load_backbone_weights
from model.checkpoint import read_checkpoint, save_checkpoint
from model.config import StereoRCNNConfig, config_from_dict, replace
from model.freeze_norm import freeze_checkpoint_norms
from model.data.kitti import Collate, StereoKittiDataset
from model.losses import LOSS_NAMES, UncertaintyWeighting
from model.precision import autocast, check_precision, fp32_head_outputs, fp32_losses
from model.training.run_settings import load_optimizer_state, load_weights, new_run_settings, resume_settings, resumed_log_vars
from model.stereo_rcnn import StereoRCNN, build_model
from model.training.options import TrainError, TrainOptions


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


def close_distributed() -> None:
    """Destroy the process group :func:`train` initialised under torchrun (a no-op otherwise)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def _device(name: str | None, local_rank: int) -> torch.device:
    """The device this rank trains on: ``name`` (default cuda when available), GPU ``local_rank``."""
    if name is None:
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise TrainError("--device cuda: no CUDA device available")
    dev = torch.device(f"cuda:{local_rank}" if name == "cuda" else "cpu")
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    return dev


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


def lr_at(cfg: StereoRCNNConfig, step: int, total_steps: int, iters_per_epoch: int) -> float:
    """Linear warm-up, then SGD: x0.1 every ``lr_step_epochs`` epochs (paper); AdamW: cosine to 5 %."""
    warm = min(1.0, (step + 1) / max(1, cfg.warmup_iters))
    if cfg.optimizer == "sgd":
        return cfg.lr * warm * 0.1 ** (step // max(1, cfg.lr_step_epochs * iters_per_epoch))
    t = min(1.0, step / max(1, total_steps))
    return cfg.lr * warm * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t)))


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
    from geometry.eval.kitti_eval import evaluate_folders
    from model.predict import predict_folder

    ids = select_frames(KittiFolder(data), split, limit)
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


def _start_settings(preset: str | StereoRCNNConfig, opts: TrainOptions, last_path: Path
                    ) -> tuple[dict | None, StereoRCNNConfig, str, dict[str, list]]:
    """(the checkpoint resumed from or None, config, precision, resume changes ``{name: [old, new]}``)."""
    if not opts.resume:
        cfg, precision = new_run_settings(preset, opts)
        return None, cfg, precision, {}
    if not last_path.is_file():
        raise TrainError(f"--resume: {last_path} does not exist")
    ckpt = read_checkpoint(last_path)
    cfg, precision, changes = resume_settings(ckpt, last_path, preset, opts)
    return ckpt, cfg, precision, changes


def _freeze_norms(ckpt: dict, data: str | Path, opts: TrainOptions) -> dict:
    """The checkpoint with its GroupNorms frozen on training frames (``--freeze-norm``); its
    optimizer moments belong to the normalised layers and are dropped."""
    gn_cfg = config_from_dict(ckpt["config"])
    frames = StereoKittiDataset(data, opts.train_split, gn_cfg, train=False)
    frozen = freeze_checkpoint_norms(ckpt["model"], gn_cfg, frames, Collate(gn_cfg.pad_multiple))
    return {**{k: v for k, v in ckpt.items() if k != "optimizer"}, "model": frozen}


def _check_validation_split(data: str | Path, split: str | Path) -> None:
    # fail before training, not after it: an empty validation split would only be found at the end
    if not KittiFolder(data).split_ids(split):
        raise TrainError(f"validation split {split!r} of {data} has no frames "
                         "(pass another --val-split, or --val-every 0 to train without validation)")


def _with_box_silhouette(cfg: StereoRCNNConfig, data: str | Path, opts: TrainOptions, rank: int) -> StereoRCNNConfig:
    """The config with a box silhouette: the preset's (or checkpoint's), else measured on the training labels."""
    if cfg.box_silhouette is not None:
        return cfg
    # measured once per run and kept in the config (checkpoints, ONNX): the geometry maps predicted
    # label-style boxes to projected 3D boxes with it
    silhouette, counts = fit_box_silhouette_folder(data, opts.train_split, cfg.classes,
                                                   progress=opts.progress and rank == 0)
    cfg = replace(cfg, box_silhouette=tuple(tuple(round(float(v), 5) for v in row) for row in silhouette))
    if rank == 0:
        print("train: box silhouette (left, top, right, bottom) " + ", ".join(
            f"{c}: {list(row)} from {n} labels" for c, row, n in zip(cfg.classes, cfg.box_silhouette, counts)),
            file=sys.stderr)
    return cfg


def _total_steps(opts: TrainOptions, cfg: StereoRCNNConfig, iters_per_epoch: int, ckpt: dict | None,
                 last_path: Path, resume_changes: dict[str, list]) -> int:
    """The schedule's length in iterations; on resume, never below the checkpoint's step."""
    epochs = opts.epochs if opts.epochs is not None else cfg.epochs
    total_steps = opts.iters if opts.iters is not None else epochs * iters_per_epoch
    if ckpt is not None:
        if total_steps < int(ckpt["step"]):
            raise TrainError(f"--resume: {last_path} is at step {int(ckpt['step'])}, past the {total_steps} "
                             "iterations asked for (pass a larger --iters/--epochs)")
        before = (ckpt.get("run") or {}).get("total_steps")
        if before is not None and before != total_steps:
            resume_changes["total_steps"] = [before, total_steps]
    return total_steps


def _restore(ckpt: dict, model: StereoRCNN, uncertainty: UncertaintyWeighting, opt: torch.optim.Optimizer,
             head_change: str | None, last_path: Path, rank: int) -> tuple[int, int, dict]:
    """Put a resumed checkpoint's optimizer state and loss weights back; returns (step, epoch, metrics)."""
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
    return int(ckpt["step"]), int(ckpt["epoch"]), dict(ckpt.get("metrics") or {})


def train(data: str | Path, preset: str | StereoRCNNConfig, out: str | Path,
          options: TrainOptions | None = None) -> dict:
    """Train ``preset`` (a preset name or a config) on ``data`` into the run folder ``out`` and return
    ``{"step", "epoch", "loss", "losses", "metrics", "checkpoint", "rank", "it_per_s", "stopped"}``.

    ``options``: :class:`model.training.options.TrainOptions` (default: all defaults). The options that
    override the preset are saved in the checkpoint. ``stopped`` says why a run ended before its
    last step (the time limit; else None)."""
    opts = options or TrainOptions()
    opts.check()
    if opts.threads is not None:
        torch.set_num_threads(opts.threads)
    rank, world, local_rank = _distributed()
    dev = _device(opts.device, local_rank)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    last_path = out / "last.pt"
    ckpt, cfg, precision, resume_changes = _start_settings(preset, opts, last_path)
    if cfg.batch_size < 1 or (opts.iters is not None and opts.iters < 1) or (opts.epochs is not None and opts.epochs < 1):
        raise TrainError("batch size, --iters and --epochs must be positive")
    if opts.validation_every is not None:
        _check_validation_split(data, opts.val_split)
    cfg = _with_box_silhouette(cfg, data, opts, rank)
    if "norm" in resume_changes:
        ckpt = _freeze_norms(ckpt, data, opts)

    torch.manual_seed(opts.seed + rank)
    dataset = StereoKittiDataset(data, opts.train_split, cfg, train=True, seed=opts.seed, cache=opts.cache_images)
    sampler = EpochSampler(len(dataset), opts.seed, rank, world)
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=cfg.batch_size, sampler=sampler, num_workers=opts.num_workers,
        collate_fn=Collate(cfg.pad_multiple), drop_last=False, persistent_workers=False)
    iters_per_epoch = math.ceil(sampler.per_rank / cfg.batch_size)
    total_steps = _total_steps(opts, cfg, iters_per_epoch, ckpt, last_path, resume_changes)

    model = build_model(cfg)
    if opts.backbone_weights is not None and ckpt is None:
        load_backbone_weights(model.backbone, opts.backbone_weights)
    uncertainty = UncertaintyWeighting(LOSS_NAMES)
    head_change = load_weights(model, ckpt["model"]) if ckpt is not None else None
    # NHWC: the layout oneDNN's convolutions work in (NCHW activations are reordered per call)
    model.to(dev, memory_format=torch.channels_last).train()
    uncertainty.to(dev)
    if precision != "fp32":
        fp32_head_outputs(model)
    objective = TrainingObjective(model, uncertainty, precision)
    opt = make_optimizer(cfg, model, uncertainty)
    position = _restore(ckpt, model, uncertainty, opt, head_change, last_path, rank) if ckpt is not None else (0, 0, {})
    net: torch.nn.Module = objective
    if world > 1:
        # the whole objective: the log-variances' gradients are all-reduced with the network's
        net = torch.nn.parallel.DistributedDataParallel(
            objective, device_ids=[dev.index] if dev.type == "cuda" else None)
    loop = _TrainingLoop(data, out, cfg, opts, dev, rank, world, model, uncertainty, opt, net, dataset, sampler,
                         loader, iters_per_epoch, total_steps,
                         {"precision": precision, "total_steps": total_steps, "seed": opts.seed})
    return loop.run(*position, resume_changes)


class _TrainingLoop:
    """The iterations of one run after its setup: the optimisation steps epoch by epoch, the log
    lines, validation, checkpoints and the time limit (rank 0 logs, validates and writes)."""

    def __init__(self, data: str | Path, out: Path, cfg: StereoRCNNConfig, opts: TrainOptions, dev: torch.device,
                 rank: int, world: int, model: StereoRCNN, uncertainty: UncertaintyWeighting,
                 opt: torch.optim.Optimizer, net: torch.nn.Module, dataset: StereoKittiDataset,
                 sampler: EpochSampler, loader, iters_per_epoch: int, total_steps: int, run_info: dict) -> None:
        self.data, self.out, self.cfg, self.opts, self.dev = data, out, cfg, opts, dev
        self.rank, self.world = rank, world
        self.model, self.uncertainty, self.opt, self.net = model, uncertainty, opt, net
        self.dataset, self.sampler, self.loader = dataset, sampler, loader
        self.iters_per_epoch, self.total_steps, self.run_info = iters_per_epoch, total_steps, run_info
        self.last_path = out / "last.pt"
        self.val_every = opts.validation_every
        self.sample_gen = torch.Generator()
        self.step = self.epoch = 0
        self.metrics: dict = {}
        self.last_losses: dict[str, float] = {}
        self.last_total = float("nan")
        self.it_per_s = 0.0

    def run(self, step: int, epoch: int, metrics: dict, resume_changes: dict[str, list]) -> dict:
        """Train from ``step`` (in ``epoch``) to the end of the schedule or the time limit; the summary."""
        self.step, self.epoch, self.metrics = step, epoch, metrics
        log = open(self.out / "log.jsonl", "a") if self.rank == 0 else None
        if log is not None and resume_changes:
            log.write(json.dumps({"type": "resume", "step": step, "changes": resume_changes}) + "\n")
            log.flush()
            tqdm.write("train --resume: " + ", ".join(f"{k} {a} -> {b}" for k, (a, b) in resume_changes.items()),
                       file=sys.stderr)
        bar = tqdm(total=self.total_steps, initial=step, desc=f"train {self.cfg.name}", unit="it",
                   disable=not self.opts.progress or self.rank != 0)
        try:
            stopped = self._epochs(log, bar)
            if self.rank == 0:
                self._save(self.last_path)
                if not (self.out / f"step_{self.step:07d}.pt").exists():
                    self._save(self.out / f"step_{self.step:07d}.pt")
        finally:
            bar.close()
            if log is not None:
                log.close()
        if stopped is not None and self.rank == 0:
            print(f"train: {stopped}; continue with --resume", file=sys.stderr)
        return {"step": self.step, "epoch": self.epoch, "loss": self.last_total, "losses": self.last_losses,
                "metrics": self.metrics, "checkpoint": str(self.last_path), "rank": self.rank,
                "it_per_s": self.it_per_s, "stopped": stopped}

    def _epochs(self, log, bar) -> str | None:
        """Run the iterations; returns why the run stopped early (the time limit) or None."""
        t_start, step_start = time.perf_counter(), self.step
        cfg, limit = self.cfg, self.opts.time_limit_min
        while self.step < self.total_steps:
            self.dataset.set_epoch(self.epoch)
            # a resumed run starts where the interrupted one was in its epoch
            done = self.step - self.epoch * self.iters_per_epoch
            self.sampler.set_epoch(self.epoch, done * cfg.batch_size if 0 < done < self.iters_per_epoch else 0)
            for left, right, targets, _ in self.loader:
                if self.step >= self.total_steps:
                    break
                self._optimise(left, right, targets)
                self.it_per_s = (self.step - step_start) / max(1e-9, time.perf_counter() - t_start)
                bar.update(1)
                self._report(log, bar)
                if limit is not None and self.step < self.total_steps and _out_of_time(
                        time.perf_counter() - t_start >= 60.0 * limit, self.world, self.dev):
                    return f"time limit of {limit:g} min reached at step {self.step} of {self.total_steps}"
            else:
                self.epoch += 1
                continue
            break
        return None

    def _optimise(self, left: torch.Tensor, right: torch.Tensor, targets: list[dict[str, torch.Tensor]]) -> None:
        """One optimisation step at the schedule's learning rate."""
        # the anchor/RoI sampling of a step depends on (seed, rank, step) only, so a resumed
        # run draws what the interrupted one would have drawn
        self.sample_gen.manual_seed(_step_seed(self.opts.seed, self.rank, self.step))
        for g in self.opt.param_groups:
            g["lr"] = lr_at(self.cfg, self.step, self.total_steps, self.iters_per_epoch)
        targets = [{k: v.to(self.dev) for k, v in t.items()} for t in targets]
        total, losses = train_step(self.net, self.opt, left.to(self.dev), right.to(self.dev), targets,
                                   self.sample_gen, grad_clip=self.cfg.grad_clip, clip_params=self.model.parameters())
        self.step += 1
        self.last_total = float(total.detach())
        self.last_losses = {k: float(v.detach()) for k, v in losses.items()}

    def _report(self, log, bar) -> None:
        """After a step: the log line, validation and checkpoints on rank 0; the others wait for its validation."""
        step, epoch = self.step, self.epoch
        do_val = self.val_every is not None and (step % self.val_every == 0 or step == self.total_steps)
        if self.rank == 0:
            bar.set_postfix(loss=f"{self.last_total:.3f}", **_headline(self.metrics))
            if step % self.opts.log_every == 0 or step == self.total_steps:
                log.write(json.dumps({"type": "train", "step": step, "epoch": epoch,
                                      "lr": self.opt.param_groups[0]["lr"], "loss": self.last_total,
                                      **self.last_losses, "it_per_s": self.it_per_s}) + "\n")
                log.flush()
            if do_val:
                self.metrics = validate(self.model, self.cfg, self.data, self.opts.val_split,
                                        self.out / f"val_{step:07d}", limit=self.opts.val_limit,
                                        device=str(self.dev), align=self.opts.val_align)
                log.write(json.dumps({"type": "val", "step": step, "epoch": epoch, "metrics": self.metrics}) + "\n")
                log.flush()
                self.model.train()
                self._save(self.out / f"step_{step:07d}.pt")
            if step % self.opts.checkpoint_every == 0:
                self._save(self.last_path)
        if do_val and self.world > 1:
            import torch.distributed as dist

            dist.barrier()  # the other ranks wait for rank 0's validation instead of racing ahead

    def _save(self, path: Path) -> None:
        save_checkpoint(path, self.model, self.cfg, self.opt, self.uncertainty, self.epoch, self.step, self.metrics,
                        self.run_info)


def _out_of_time(local: bool, world: int, dev: torch.device) -> bool:
    """Whether to stop now: rank 0's clock decides for every rank, so that all stop at one step
    (a rank that left alone would hang the others in the next all-reduce)."""
    if world == 1:
        return local
    import torch.distributed as dist

    flag = torch.tensor([float(local)], device=dev)
    dist.broadcast(flag, src=0)
    return bool(flag.item())
