"""The pieces of the official-weights benchmark that need no full-size run: the demo pair it
measures on, and the release-format file it imports (bench/experiments/official_release_file.py)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import torch

from bench.experiments import bench_official
from model.config import get_preset
from model.official.importer import expected_shapes, import_official, random_release_state
from model.checkpoint import load_checkpoint
from tests.support import REPO


def test_demo_pair_is_the_kitti_frame_with_its_calibration():
    fid, left, right, stereo = bench_official.demo_pair()
    assert fid == "srcnn_demo"
    assert left.shape == right.shape == (375, 1242, 3) and left.dtype == np.uint8
    assert not np.array_equal(left, right)
    assert abs(stereo.fx - 721.5377) < 1e-3 and abs(stereo.baseline_m - 0.5327) < 1e-3


def test_release_file_script_writes_what_import_official_reads(tmp_path):
    """The script's file goes through import-official (legacy pickle, Python 2 strings) and loads
    back as the very weights random_release_state gives for that seed."""
    out = tmp_path / "stereo_rcnn_random.pth"
    done = subprocess.run([sys.executable, "-m", "bench.experiments.official_release_file", "--out", str(out),
                           "--preset", "official-tiny", "--seed", "3"], capture_output=True, text=True, cwd=REPO,
                          env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["bytes"] == out.stat().st_size
    assert out.read_bytes()[:1] == b"\x80"  # the legacy format, not a zip archive
    rec = import_official(out, tmp_path / "official.pt", preset="official-tiny")
    model, cfg, ckpt = load_checkpoint(rec["out"])
    assert cfg.name == "official-tiny" and ckpt["epoch"] == 13
    want = random_release_state(expected_shapes(get_preset("official-tiny")), seed=3)
    got = model.state_dict()
    assert all(torch.equal(got[k], v) for k, v in want.items())
    other = random_release_state(expected_shapes(get_preset("official-tiny")), seed=4)
    assert not torch.equal(got["RCNN_top.0.weight"], other["RCNN_top.0.weight"])
