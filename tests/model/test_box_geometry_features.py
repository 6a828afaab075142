"""The box head's geometry branch (``box_geometry_features``): its inputs, its zero start, the
growth of an older checkpoint, and its ONNX export."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from export.onnx_export import export_model
from export.parity import check_parity, network_inputs
from geometry.calib import KITTI_P2
from model.config import config_to_dict, get_preset
from model.roi_heads import StereoBoxHead, box_geometry_features
from model.stereo_rcnn import build_model
from tests.support import REPO



def test_features_are_aspect_ratios_and_sizes_per_pixel_of_disparity() -> None:
    # a 1.5 m high, 4 m wide object at 20 m (f 720, baseline 0.54): 54 x 144 px, disparity 19.44 px
    left = torch.tensor([[400.0, 150.0, 544.0, 204.0]])
    right = left - torch.tensor([[19.44, 0.0, 19.44, 0.0]])
    g = box_geometry_features(left, right)[0]
    assert g[0].item() == pytest.approx(math.log(144 / 54), abs=1e-5)
    assert g[1].item() == pytest.approx(0.0, abs=1e-6)
    assert math.exp(g[2].item()) * 0.54 == pytest.approx(1.5, rel=1e-4)  # height / baseline
    assert math.exp(g[3].item()) * 0.54 == pytest.approx(4.0, rel=1e-4)  # extent / baseline
    # degenerate boxes (zero size, no or negative disparity) stay finite
    bad = torch.tensor([[10.0, 10.0, 10.0, 10.0]])
    assert torch.isfinite(box_geometry_features(bad, bad + 5.0)).all()


def test_branch_starts_at_zero_and_then_changes_only_dimensions_and_viewpoint() -> None:
    torch.manual_seed(0)
    plain = StereoBoxHead(8, 7, 32, 2)
    grown = StereoBoxHead(8, 7, 32, 2, geometry_features=True)
    grown.load_state_dict(plain.state_dict(), strict=False)
    pl, pr = torch.randn(5, 8, 7, 7), torch.randn(5, 8, 7, 7)
    rl = torch.tensor([[10.0, 20.0, 60.0, 50.0]]).repeat(5, 1) * torch.arange(1, 6)[:, None]
    rr = rl - 4.0 * torch.tensor([[1.0, 0.0, 1.0, 0.0]])
    a, b = plain(pl, pr), grown(pl, pr, rl, rr)
    for k in a:
        torch.testing.assert_close(a[k], b[k])
    with torch.no_grad():
        grown.geometry_dim.weight.normal_()
        grown.geometry_viewpoint.weight.normal_()
    c = grown(pl, pr, rl, rr)
    torch.testing.assert_close(c["class_logits"], a["class_logits"])
    torch.testing.assert_close(c["box_deltas"], a["box_deltas"])
    assert not torch.allclose(c["dim_deltas"], a["dim_deltas"])
    assert not torch.allclose(c["viewpoint"], a["viewpoint"])
    with pytest.raises(ValueError, match="RoI boxes"):
        grown(pl, pr)


def test_grow_checkpoint_keeps_the_outputs_and_refuses_what_does_not_fit(tmp_path: Path) -> None:
    cfg = replace(get_preset("tiny"), classes=("Car",), dimension_priors=((1.5, 1.6, 3.9),))
    model = build_model(cfg)
    old = tmp_path / "old.pt"
    torch.save({"model": model.state_dict(), "config": config_to_dict(cfg), "optimizer": {"x": 1}, "epoch": 1,
                "step": 7, "uncertainty": {}, "metrics": {}, "run": {}}, old)
    new = tmp_path / "run" / "last.pt"
    run = [sys.executable, str(REPO / "scripts" / "grow_checkpoint.py")]
    done = subprocess.run(run + [str(old), str(new), "box_geometry_features"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    ckpt = torch.load(new, map_location="cpu", weights_only=False)
    assert ckpt["config"]["box_geometry_features"] is True and ckpt["optimizer"] is None and ckpt["step"] == 7
    grown = build_model(replace(cfg, box_geometry_features=True))
    grown.load_state_dict(ckpt["model"])  # strict: every weight is there
    bad = subprocess.run(run + [str(new), str(tmp_path / "x.pt"), "no_such_field"], capture_output=True, text=True)
    assert bad.returncode == 2 and "fields must be among" in bad.stderr
    # weights the grown network does not have: refused, nothing written
    state = dict(ckpt["model"], **{"roi_heads.box_head.stray.weight": torch.zeros(2)})
    torch.save(dict(ckpt, model=state), tmp_path / "stray.pt")
    stray = subprocess.run(run + [str(tmp_path / "stray.pt"), str(tmp_path / "z.pt"), "box_geometry_features"],
                           capture_output=True, text=True)
    assert stray.returncode == 2 and "does not fit" in stray.stderr and not (tmp_path / "z.pt").exists()
    missing = subprocess.run(run + [str(tmp_path / "none.pt"), str(tmp_path / "y.pt"), "box_geometry_features"],
                             capture_output=True, text=True)
    assert missing.returncode == 2 and missing.stderr.strip() == f"grow_checkpoint: {tmp_path / 'none.pt'}: no such file"


def test_export_with_the_branch_matches_pytorch(tmp_path: Path) -> None:
    cfg = replace(get_preset("tiny"), box_geometry_features=True, box_score_thresh=0.0, detections_per_image=10)
    torch.manual_seed(1)
    model = build_model(cfg).eval()
    with torch.no_grad():  # a branch that contributes, as after training
        for layer in (model.roi_heads.box_head.geometry_dim, model.roi_heads.box_head.geometry_viewpoint):
            layer.weight.normal_(std=0.1)
    path = tmp_path / "g.onnx"
    export_model(model, cfg, path)
    # textured noise: a random network finds "objects" anywhere, ties are improbable
    rng = np.random.default_rng(3)
    image = lambda: np.clip(128 + rng.normal(0, 40, (188, 621, 3)), 0, 255).astype(np.uint8)  # noqa: E731
    pairs = [("noise", *network_inputs(image(), image(), cfg, float(KITTI_P2[0, 0])))]
    report = check_parity(model, str(path), pairs, forced_empty=False)
    assert report.ok, report
    assert report.pairs[0].num_torch > 0
