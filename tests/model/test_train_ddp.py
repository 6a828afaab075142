"""DistributedDataParallel under torchrun on the CPU (gloo): two ranks share the frames, rank 0 saves."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import torch

from model.data.synth import SynthSettings, generate_dataset


def test_torchrun_two_ranks(tmp_path):
    data = tmp_path / "synth"
    generate_dataset(data, 4, seed=5, val_fraction=0.5, progress=False,
                     settings=SynthSettings(image_scale=0.3, max_objects=5, z_range_m=(5.0, 25.0)))
    torchrun = Path(sys.executable).with_name("torchrun")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [str(torchrun), "--nproc_per_node", "2", "--standalone", "-m", "stereo_rcnn", "train", "--data", str(data),
         "--preset", "tiny", "--out", str(tmp_path / "run"), "--iters", "3", "--train-split", "all",
         "--log-every", "1", "--threads", "1", "--device", "cpu"],
        env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    # one log (rank 0 only); each rank holds 2 of the 4 frames, so an epoch is 2 iterations
    assert [(x["step"], x["epoch"]) for x in lines] == [(1, 0), (2, 0), (3, 1)]
    ckpt = torch.load(tmp_path / "run" / "last.pt", map_location="cpu", weights_only=False)
    assert ckpt["step"] == 3 and not any(k.startswith("module.") for k in ckpt["model"])
