"""``stereo-rcnn predict --checkpoint CKPT``: the whole pipeline in torch.

Network (``model.stereo_rcnn``) -> ``Detections`` in the submitted images' pixels ->
``geometry.pipeline.objects3d.estimate_objects`` (estimator, dense alignment, rectify) -> per frame a KITTI
result file ``NNNNNN.txt`` (16 fields; an empty file when nothing is found) and ``NNNNNN.json``
``{"frame_id", "image": {"width", "height"}, "objects": [/detect object records, docs/SERVICE.md]}``.
Arguments are defined in ``stereo_rcnn.commands.predict``.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from geometry.calib import RectifiedStereo
from geometry.kitti.dataset import KittiFolder
from geometry.detections import OUTPUT_NAMES, Detections
from geometry.errors import GeometryError
from geometry.pipeline.objects3d import estimate_objects
from geometry.kitti.records import dropped_records, kitti_lines, object_records
from model.config import StereoRCNNConfig, config_from_dict
from model.data.kitti import pad_batch, resize_pair, to_tensor
from model.stereo_rcnn import StereoRCNN, build_model


class CheckpointError(GeometryError):
    """A checkpoint file that cannot be used."""


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[StereoRCNN, StereoRCNNConfig, dict]:
    """(model in eval mode on ``device``, its config, the raw checkpoint dict)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: no such file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is bad input
        raise CheckpointError(f"checkpoint {path}: cannot read ({exc})") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt or "config" not in ckpt:
        raise CheckpointError(f"checkpoint {path}: not a stereo-rcnn checkpoint (needs 'model' and 'config')")
    cfg = config_from_dict(ckpt["config"])
    model = build_model(cfg)
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval(), cfg, ckpt


def preprocess(left_rgb: np.ndarray, right_rgb: np.ndarray, cfg: StereoRCNNConfig
               ) -> tuple[torch.Tensor, torch.Tensor, tuple[float, float]]:
    """(H, W, 3) uint8 RGB pair -> (1, 3, h, w) float tensors resized and padded per the input
    policy, and (sx, sy) network pixels per image pixel."""
    left, right, scale = resize_pair(left_rgb, right_rgb, cfg)
    return (pad_batch([to_tensor(left)], cfg.pad_multiple), pad_batch([to_tensor(right)], cfg.pad_multiple),
            scale)


@torch.no_grad()
def detect(model: StereoRCNN, cfg: StereoRCNNConfig, left_rgb: np.ndarray, right_rgb: np.ndarray,
           device: str | torch.device = "cpu") -> Detections:
    """Network detections of one pair, in the submitted images' pixels."""
    left, right, (sx, sy) = preprocess(left_rgb, right_rgb, cfg)
    outputs, _ = model(left.to(device), right.to(device))
    fields = {k: outputs[0][k].detach().cpu().numpy() for k in OUTPUT_NAMES if k in outputs[0]}
    # the network clips to the padded input; clip again to the submitted image (as the service does)
    h, w = left_rgb.shape[:2]
    return Detections.from_outputs(fields).rescaled(1.0 / sx, 1.0 / sy).clipped(w, h)


def write_frame(out_dir: Path, frame_id: str, dets: Detections, stereo: RectifiedStereo, left_rgb: np.ndarray,
                right_rgb: np.ndarray, class_names: tuple[str, ...], align: bool,
                dimension_priors: np.ndarray | None = None, silhouette: np.ndarray | None = None) -> int:
    """3D boxes of one frame's detections, written as NNNNNN.txt and NNNNNN.json; returns the
    number of objects written."""
    h, w = left_rgb.shape[:2]
    objs = estimate_objects(dets, stereo, left_rgb, right_rgb, align=align, image_size=(w, h),
                            dimension_priors=dimension_priors, silhouette=silhouette)
    lines = kitti_lines(dets, objs, class_names)
    records = object_records(dets, objs, class_names)
    _atomic_text(out_dir / f"{frame_id}.txt", "".join(line + "\n" for line in lines))
    _atomic_text(out_dir / f"{frame_id}.json", json.dumps(
        {"frame_id": frame_id, "image": {"width": int(w), "height": int(h)}, "objects": records,
         "dropped": dropped_records(dets, objs, class_names)}))
    return len(lines)


def predict_folder(model: StereoRCNN, cfg: StereoRCNNConfig, data: str | Path, out: str | Path, *,
                   split: str | Path | None = "val", subset: str = "training", align: bool = True,
                   score_threshold: float | None = None,
                   limit: int | None = None, device: str | torch.device = "cpu", progress: bool = True) -> dict:
    """Run the pipeline over a split of a KITTI-layout folder's ``subset`` (``training`` or
    ``testing``); returns ``{"frames", "objects"}``."""
    folder = KittiFolder(data, subset)
    ids = folder.split_ids(split)
    if limit is not None:
        ids = ids[: max(0, int(limit))]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    was_training = model.training
    model.eval()
    total = 0
    try:
        for fid in tqdm(ids, desc="predict", unit="frame", disable=not progress):
            left, right = folder.read_left(fid), folder.read_right(fid)
            dets = detect(model, cfg, left, right, device)
            if score_threshold is not None:
                dets = dets[dets.scores >= score_threshold]
            total += write_frame(out, fid, dets, folder.calib(fid).stereo, left, right, cfg.classes, align,
                                 np.asarray(cfg.dimension_priors, dtype=np.float64), cfg.silhouette_array())
    finally:
        model.train(was_training)
    return {"frames": len(ids), "objects": total}


def run(args: argparse.Namespace) -> int:
    device = "cuda" if torch.cuda.is_available() else "cpu"
    model, cfg, _ = load_checkpoint(args.checkpoint, device)
    summary = predict_folder(model, cfg, args.data, args.out, split=args.split,
                             subset=getattr(args, "subset", "training"), align=not args.no_align,
                             score_threshold=args.score_threshold, limit=args.limit, device=device)
    print(f"predict: {summary['frames']} frames, {summary['objects']} objects -> {args.out}")
    return 0


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
