"""``stereo-rcnn train``: train a preset on a KITTI-layout folder (KITTI or synthetic).

The flags are the fields of :class:`model.training.options.TrainOptions`; :func:`model.training.train.train`
runs them (the run folder's files: model/training/train.py). Under ``torchrun`` every rank runs this command.
"""

from __future__ import annotations

import argparse

from model.config import BOX_TARGETS
from model.precision import PRECISIONS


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
    p.add_argument("--reference-focal", type=float, default=None, metavar="PX",
                   help="resize each camera's images by S x PX / its focal length instead of by S alone, so "
                        "that the network sees every lens at the focal length S x PX (a model for many cameras)")
    p.add_argument("--freeze-norm", action="store_true",
                   help="with --resume: freeze a GroupNorm checkpoint's norms into per-channel scale and shift, "
                        "measured on training frames (a faster network whose output does not depend on the "
                        "image size; docs/MODEL.md)")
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
    from model.training.train import close_distributed, train
    from model.training.options import TrainOptions

    options = TrainOptions(
        iters=args.iters, epochs=args.epochs, resume=args.resume, device=args.device,
        backbone_weights=args.backbone_weights, val_every=args.val_every, train_split=args.train_split,
        val_split=args.val_split, val_limit=args.val_limit, lr=args.lr, batch_size=args.batch_size,
        optimizer=args.optimizer, flip=not args.no_flip, input_scale=args.input_scale,
        reference_focal_px=args.reference_focal, freeze_norm=args.freeze_norm,
        box_target=args.box_target,
        num_workers=args.workers, seed=args.seed, checkpoint_every=args.checkpoint_every, log_every=args.log_every,
        precision=args.precision, time_limit_min=args.time_limit, threads=args.threads)
    summary = train(args.data, args.preset, args.out, options)
    if summary.get("rank", 0) == 0:
        print(f"train: {summary['step']} iterations, last loss {summary['loss']:.4f} -> {summary['checkpoint']}")
    close_distributed()
    return 0
