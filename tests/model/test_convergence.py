"""An honest convergence test: the tiny preset overfits a handful of synthetic frames on the CPU, and
predict -> geometry.eval.kitti_eval on the same frames gives AP_2d@0.7 (moderate, R40) >= 90.

The 3D heads must learn as well: the dimension and viewpoint losses (from which the 3D boxes are
built) must fall to under half of where they start (mean of the last tenth of the logged steps
against the first tenth). Measured on this setup at step 570 of 800 (a run on a loaded machine):
dimensions 0.053 -> 0.016 (x0.30), viewpoint 0.53 -> 0.093 (x0.17).

The frames are rendered at half KITTI resolution with many near cars, so that the moderate
difficulty holds >= 41 ground-truth cars (the devkit's threshold sampling needs that many for an
AP of 90 to be reachable); tiny runs at its own input scale (0.5) on them, i.e. 320x96. One torch
thread: under ``pytest -n 2`` (and on a shared machine) OpenMP threads would spin against each other.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from geometry.kitti.dataset import KittiFolder
from geometry.eval.kitti_eval import evaluate_folders
from model.config import get_preset, replace
from geometry.synth.dataset import generate_dataset
from geometry.synth.settings import SynthSettings
from model.checkpoint import load_checkpoint
from model.predict import predict_folder
from model.training.train import train
from model.training.options import TrainOptions

FRAMES = 12
ITERS = 800
FALL = 0.5  # last tenth of the logged 3D-head losses below this fraction of the first tenth


def _moderate_cars(root) -> int:
    folder = KittiFolder(root)
    n = 0
    for fid in folder.split_ids(None):
        for o in folder.labels(fid):
            n += int(o.type == "Car" and o.bbox[3] - o.bbox[1] >= 25 and o.occluded <= 1 and o.truncated <= 0.3)
    return n


@pytest.mark.slow
def test_tiny_overfits_synthetic_frames(tmp_path):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _run(tmp_path)
    finally:
        torch.set_num_threads(threads)


def _run(tmp_path):
    data = tmp_path / "synth"
    generate_dataset(data, FRAMES, seed=7, val_fraction=0.0, progress=False,
                     settings=SynthSettings(image_scale=0.5, max_objects=24, z_range_m=(5.0, 24.0),
                                            x_limit_m=15.0, van_probability=0.0))
    assert _moderate_cars(data) >= 41
    cfg = replace(get_preset("tiny"), flip=False, warmup_iters=20)
    summary = train(data, cfg, tmp_path / "run", TrainOptions(iters=ITERS, train_split="train", val_split=None,
                                                              checkpoint_every=10**9, progress=False, seed=0,
                                                              cache_images=True))
    assert summary["step"] == ITERS and np.isfinite(summary["loss"])
    logged = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    steps = [x for x in logged if x["type"] == "train"]
    tenth = max(1, len(steps) // 10)
    for term in ("dimensions", "viewpoint"):
        first = float(np.mean([x[term] for x in steps[:tenth]]))
        last = float(np.mean([x[term] for x in steps[-tenth:]]))
        assert np.isfinite(first) and first > 0 and last < FALL * first, f"{term} loss {first:.4f} -> {last:.4f}"
    model, cfg_loaded, _ = load_checkpoint(tmp_path / "run" / "last.pt")
    # the checkpoint's config is the run's: the preset plus the box silhouette train measured
    assert cfg_loaded.box_silhouette is not None and replace(cfg_loaded, box_silhouette=None) == cfg
    predict_folder(model, cfg_loaded, data, tmp_path / "pred", split="train", align=True, progress=False)
    r40 = evaluate_folders(data, tmp_path / "pred", "train")["Car"]["R40"]
    ap = r40["2d@0.7"]
    assert ap[1] >= 90.0, f"AP_2d@0.7 easy/moderate/hard = {ap}"
    # the 3D heads learn too (measured with this seed: AP_bev@0.5 32.9, AP_3d@0.5 25.3 moderate,
    # with alignment); the floors leave room for CPU-to-CPU float differences
    assert r40["bev@0.5"][1] >= 15.0, f"AP_bev@0.5 = {r40['bev@0.5']}"
    assert r40["3d@0.5"][1] >= 10.0, f"AP_3d@0.5 = {r40['3d@0.5']}"
