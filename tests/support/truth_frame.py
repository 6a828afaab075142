"""A synthetic frame with its perfect measurements and their 3D boxes, for the 3D confidence's tests
(its run-time half in tests/geometry/pipeline, its fit in tests/geometry/eval)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from geometry.eval.oracle import truth_measurements
from geometry.kitti.dataset import KittiFolder
from geometry.kitti.labels import labels_to_arrays
from geometry.pipeline.objects3d import estimate_objects
from geometry.synth.dataset import generate_dataset


def truth_frame(out: Path) -> dict:
    """One synthetic frame rendered into ``out`` with its perfect measurements (distinct scores) and
    their 3D boxes: ``{"labels", "stereo", "size", "dets", "objs"}``."""
    generate_dataset(out, 1, seed=33, val_fraction=1.0, progress=False)
    folder = KittiFolder(out)
    fid = folder.split_ids("val")[0]
    labels = folder.labels(fid)
    left = folder.read_left(fid)
    stereo = folder.calib(fid).stereo
    arr = labels_to_arrays(labels)
    cars = np.flatnonzero(arr["type"] == "Car")
    size = (left.shape[1], left.shape[0])
    truth = truth_measurements(arr, cars, stereo, size)
    truth = replace(truth, scores=np.linspace(0.95, 0.6, len(truth)).astype(np.float32))
    objs = estimate_objects(truth, stereo, None, None, align=False, image_size=size)
    assert len(truth) >= 3 and objs.valid.sum() >= 3
    return {"labels": labels, "stereo": stereo, "size": size, "dets": truth, "objs": objs}
