"""Checkpoint files (docs/CONTRACTS.md, "Checkpoint"): the one writer and the one reader.

A checkpoint is a ``torch.save`` dict with at least ``model`` (the state dict) and ``config``
(:func:`model.config.config_to_dict`). ``train`` adds ``optimizer``, ``epoch``, ``step``,
``uncertainty``, ``metrics`` and ``run``; ``import-official`` adds ``source``. ``predict
--checkpoint``, ``export`` and ``train --resume`` read them back through :func:`read_checkpoint`.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from geometry.errors import GeometryError
from geometry.version import __version__
from model.config import StereoRCNNConfig, config_from_dict, config_to_dict
from model.losses import UncertaintyWeighting
from model.stereo_rcnn import StereoRCNN, build_model


class CheckpointError(GeometryError):
    """A checkpoint file that cannot be used."""


def write_checkpoint(path: str | Path, ckpt: dict) -> None:
    """``torch.save(ckpt, path)`` atomically and durably: a temporary file beside it, flushed to the
    disk (fsync), then ``os.replace`` and the folder fsynced, so that a reader (or a run resumed after
    a crash, even a power loss) finds the old checkpoint or the new one, never half of one."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        torch.save(ckpt, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    folder = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(folder)
    finally:
        os.close(folder)


def training_checkpoint(model: StereoRCNN, cfg: StereoRCNNConfig, optimizer: torch.optim.Optimizer,
                        uncertainty: UncertaintyWeighting, epoch: int, step: int, metrics: dict,
                        run: dict | None = None) -> dict:
    """The dict a training run saves. ``run``: the training options that are not in the config
    (``precision``, ``total_steps``, ``seed``), which ``--resume`` compares against."""
    # NCHW tensors, as a model built by build_model holds them (training runs channels_last)
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    return {"model": state, "config": config_to_dict(cfg), "optimizer": optimizer.state_dict(),
            "epoch": int(epoch), "step": int(step), "uncertainty": uncertainty.as_dict(), "metrics": metrics,
            "run": dict(run or {})}


def save_checkpoint(path: Path, model: StereoRCNN, cfg: StereoRCNNConfig, optimizer: torch.optim.Optimizer,
                    uncertainty: UncertaintyWeighting, epoch: int, step: int, metrics: dict,
                    run: dict | None = None) -> None:
    """Write a training run's checkpoint (:func:`training_checkpoint`) atomically."""
    write_checkpoint(path, training_checkpoint(model, cfg, optimizer, uncertainty, epoch, step, metrics, run))


def read_checkpoint(path: str | Path) -> dict:
    """The checkpoint dict of ``path`` (tensors on the CPU); :class:`CheckpointError` unless it is one."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: no such file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is bad input
        raise CheckpointError(f"checkpoint {path}: cannot read ({exc})") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt or "config" not in ckpt:
        raise CheckpointError(f"checkpoint {path}: not a stereo-rcnn checkpoint (needs 'model' and 'config')")
    return ckpt


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[StereoRCNN, StereoRCNNConfig, dict]:
    """(model in eval mode on ``device``, its config, the raw checkpoint dict)."""
    ckpt = read_checkpoint(path)
    cfg = config_from_dict(ckpt["config"])
    model = build_model(cfg)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as exc:  # missing, unexpected or mis-shaped weights: bad input, one line
        first = str(exc).strip().splitlines()
        raise CheckpointError(f"checkpoint {path}: its weights do not fit its config "
                              f"({' '.join(first[:2])[:300]})") from None
    return model.to(device).eval(), cfg, ckpt


def checkpoint_identity(cfg: StereoRCNNConfig, step: int | None = None) -> dict[str, str]:
    """``{"name", "version", "preset"}`` of the network of a checkpoint at ``step``: the name and version
    ``export`` writes into the ONNX metadata by default, and the ``model`` of ``predict --checkpoint``'s
    result documents."""
    version = f"{__version__}+step{step}" if step is not None else __version__
    return {"name": f"stereo-rcnn-{cfg.name}", "version": version, "preset": cfg.name}
