"""The whole pipeline in torch: what ``stereo-rcnn predict --checkpoint CKPT`` runs.

Network (``model.stereo_rcnn``) -> ``Detections`` in the submitted images' pixels ->
``geometry.pipeline.objects3d.estimate_objects`` (estimator, dense alignment, rectify) -> per frame
the files of :func:`geometry.kitti.predictions.write_prediction`: ``NNNNNN.txt`` (KITTI result lines)
and ``NNNNNN.json`` (the /detect result document of docs/SERVICE.md plus ``frame_id``), as
``predict --model`` writes them.
"""

from __future__ import annotations

import time
from collections.abc import Collection
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from geometry.calib import RectifiedStereo
from geometry.detections import OUTPUT_NAMES, Detections
from geometry.kitti.dataset import KittiFolder, select_frames
from geometry.kitti.predictions import frame_document, frame_kitti_text, write_prediction
from geometry.pipeline.objects3d import estimate_objects
from model.checkpoint import checkpoint_identity, load_checkpoint
from model.config import StereoRCNNConfig
from model.data.kitti import pad_batch, resize_pair, to_tensor
from model.stereo_rcnn import StereoRCNN


def preprocess(left_rgb: np.ndarray, right_rgb: np.ndarray, cfg: StereoRCNNConfig, focal_px: float
               ) -> tuple[torch.Tensor, torch.Tensor, tuple[float, float]]:
    """(H, W, 3) uint8 RGB pair of a camera of focal length ``focal_px`` -> (1, 3, h, w) float tensors
    resized and padded per the input policy, and (sx, sy) network pixels per image pixel."""
    left, right, scale = resize_pair(left_rgb, right_rgb, cfg, focal_px)
    return (pad_batch([to_tensor(left)], cfg.pad_multiple), pad_batch([to_tensor(right)], cfg.pad_multiple),
            scale)


@torch.no_grad()
def detect(model: StereoRCNN, cfg: StereoRCNNConfig, left_rgb: np.ndarray, right_rgb: np.ndarray,
           focal_px: float, device: str | torch.device = "cpu") -> Detections:
    """Network detections of one pair (a camera of focal length ``focal_px``), in the submitted images' pixels."""
    left, right, (sx, sy) = preprocess(left_rgb, right_rgb, cfg, focal_px)
    outputs, _ = model(left.to(device), right.to(device))
    fields = {k: outputs[0][k].detach().cpu().numpy() for k in OUTPUT_NAMES if k in outputs[0]}
    # the network clips to the padded input; clip again to the submitted image (as the service does)
    h, w = left_rgb.shape[:2]
    return Detections.from_outputs(fields).rescaled(1.0 / sx, 1.0 / sy).clipped(w, h)


def predict_frame(model: StereoRCNN, cfg: StereoRCNNConfig, left_rgb: np.ndarray, right_rgb: np.ndarray,
                  stereo: RectifiedStereo, *, align: bool = True, score_threshold: float | None = None,
                  kitti_score: str = "detection", identity: dict[str, Any] | None = None,
                  device: str | torch.device = "cpu") -> tuple[str, dict[str, Any], int]:
    """(KITTI text, result document, number of objects) of one pair: what ``NNNNNN.{txt,json}`` hold.
    ``identity``: the document's ``model`` (default :func:`model.checkpoint.checkpoint_identity`)."""
    h, w = left_rgb.shape[:2]
    t0 = time.perf_counter()
    dets = detect(model, cfg, left_rgb, right_rgb, stereo.fx, device)
    network_ms = (time.perf_counter() - t0) * 1e3
    if score_threshold is not None:
        dets = dets[dets.scores >= score_threshold]
    objs = estimate_objects(dets, stereo, left_rgb, right_rgb, align=align, image_size=(w, h),
                            dimension_priors=np.asarray(cfg.dimension_priors, dtype=np.float64),
                            silhouette=cfg.silhouette_array())
    timing = {"network": network_ms, **(objs.timing_ms or {})}
    doc = frame_document(dets, objs, cfg.classes, (w, h), identity or checkpoint_identity(cfg), timing, stereo)
    return frame_kitti_text(dets, objs, cfg.classes, kitti_score), doc, int(objs.valid.sum())


def predict_folder(model: StereoRCNN, cfg: StereoRCNNConfig, data: str | Path, out: str | Path, *,
                   split: str | Path | None = "val", subset: str = "training", align: bool = True,
                   score_threshold: float | None = None, limit: int | None = None, kitti_score: str = "detection",
                   identity: dict[str, Any] | None = None, device: str | torch.device = "cpu", skip: Collection[str] = (),
                   progress: bool = True) -> dict:
    """Run the pipeline over a split of a KITTI-layout folder's ``subset`` (``training`` or
    ``testing``), the first ``limit`` frames of it; returns ``{"frames", "objects"}``."""
    folder = KittiFolder(data, subset)
    ids = [f for f in select_frames(folder, split, limit) if f not in skip]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    was_training = model.training
    model.eval()
    total = 0
    try:
        for fid in tqdm(ids, desc="predict", unit="frame", disable=not progress):
            kitti_text, doc, n = predict_frame(model, cfg, folder.read_left(fid), folder.read_right(fid),
                                               folder.calib(fid).stereo, align=align,
                                               score_threshold=score_threshold, kitti_score=kitti_score,
                                               identity=identity, device=device)
            write_prediction(out, fid, kitti_text, doc)
            total += n
    finally:
        model.train(was_training)
    return {"frames": len(ids), "objects": total}


def predict_checkpoint(checkpoint: str | Path, data: str | Path, out: str | Path, *, split: str | Path | None = "val",
                       subset: str = "training", align: bool = True, score_threshold: float | None = None,
                       limit: int | None = None, kitti_score: str = "detection", progress: bool = True,
                       skip: Collection[str] = ()) -> dict:
    """:func:`predict_folder` with the network of a checkpoint file, on the GPU when there is one."""
    device = "cuda" if torch.cuda.is_available() else "cpu"
    model, cfg, ckpt = load_checkpoint(checkpoint, device)
    return predict_folder(model, cfg, data, out, split=split, subset=subset, align=align,
                          score_threshold=score_threshold, limit=limit, kitti_score=kitti_score,
                          identity=checkpoint_identity(cfg, ckpt.get("step")), device=device, progress=progress,
                          skip=skip)
