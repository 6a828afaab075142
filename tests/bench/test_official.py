"""The pieces of the official-weights benchmark that need no full-size run: the demo pair it
measures on, and the release-format file it imports (bench/official_release_file.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "bench"))

import bench_official  # noqa: E402

from model.config import get_preset  # noqa: E402
from model.official.importer import expected_shapes, import_official, random_release_state  # noqa: E402
from model.predict import load_checkpoint  # noqa: E402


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
    done = subprocess.run([sys.executable, str(REPO / "bench" / "official_release_file.py"), "--out", str(out),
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
