"""The ``official`` architecture against an independent re-implementation of the release
(tests/support/official_reference.py), through ``import-official`` and ``load_checkpoint``: the same
random release-layout weights must give the same numbers stage by stage."""

from __future__ import annotations

import json
import math
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.support.official_reference import ReleaseStereoRCNN, randomize, release_test_forward  # noqa: E402

from geometry.boxes3d import corners_from_boxes  # noqa: E402
from model.config import get_preset  # noqa: E402
from model.official.importer import expected_shapes, import_official  # noqa: E402
from model.official.network import RELEASE_TO_PROJECT_CORNER, OfficialStereoRCNN  # noqa: E402
from model.official.release_file import save_release_file  # noqa: E402
from model.checkpoint import load_checkpoint  # noqa: E402
from model.stereo_rcnn import build_model  # noqa: E402
from stereo_rcnn.cli import main  # noqa: E402

TINY_WIDTHS = dict(width=8, fpn=32, rpn=32, top=64, kpts=16)  # the official-tiny preset
H, W = 96, 320
MEANS_BGR = torch.tensor([102.9801, 115.9465, 122.7717]).view(1, 3, 1, 1)


def close(a: torch.Tensor, b: torch.Tensor, tol: float = 1e-4) -> float:
    """max |a - b| relative to the reference's magnitude (at least 1): float32 pixel coordinates
    of a few hundred carry rounding of a few 1e-5."""
    assert a.shape == b.shape, (a.shape, b.shape)
    err = float((a.double() - b.double()).abs().max()) / max(1.0, float(b.abs().max())) if a.numel() else 0.0
    assert err <= tol, err
    return err


@pytest.fixture(scope="module")
def pair():
    torch.manual_seed(0)
    ref = ReleaseStereoRCNN(**TINY_WIDTHS).eval()
    state = randomize(ref, seed=0)
    tmp = Path(__import__("tempfile").mkdtemp())
    save_release_file(tmp / "stereo_rcnn_12_6477.pth", state)
    rec = import_official(tmp / "stereo_rcnn_12_6477.pth", tmp / "official.pt", preset="official-tiny")
    model, cfg, ckpt = load_checkpoint(rec["out"])
    g = torch.Generator().manual_seed(1)
    left = torch.rand(1, 3, H, W, generator=g) * 255
    right = torch.rand(1, 3, H, W, generator=g) * 255
    out = release_test_forward(ref, left.flip(1) - MEANS_BGR, right.flip(1) - MEANS_BGR)
    return {"ref": out, "model": model, "cfg": cfg, "ckpt": ckpt, "left": left, "right": right, "state": state}


def test_official_structure_is_the_release_resnet101():
    """Every key and shape of the full-size release network (built on the meta device)."""
    with torch.device("meta"):
        ref = ReleaseStereoRCNN()
    release = {k: tuple(v.shape) for k, v in ref.state_dict().items() if not k.endswith("num_batches_tracked")}
    ours = expected_shapes(get_preset("official"))
    assert ours == release
    assert ours["RCNN_top.0.weight"] == (2048, 512, 7, 7)
    assert ours["RCNN_kpts.12.weight"] == (256, 256, 2, 2) and ours["kpts_class.weight"] == (6, 256, 1, 1)
    assert ours["RCNN_bbox_pred.weight"] == (12, 2048) and ours["RCNN_dim_orien_pred.weight"] == (10, 2048)
    assert sum(k.startswith("RCNN_layer3.0.") and k.endswith("conv1.weight") for k in ours) == 23
    params = sum(math.prod(s) for s in ours.values())
    assert 1.0e8 < params < 1.1e8  # about 420 MB in float32


def test_release_file_holds_python2_strings(tmp_path):
    save_release_file(tmp_path / "f.pth", {"a.weight": torch.zeros(2)})
    raw = (tmp_path / "f.pth").read_bytes()
    assert raw[:1] == b"\x80" and pickle.SHORT_BINSTRING + bytes([8]) + b"a.weight" in raw


def test_release_file_saved_from_cuda_tensors_loads_on_cpu(tmp_path):
    """The release saved CUDA tensors (storage type torch.cuda.FloatStorage, location cuda:0):
    they load on a CPU-only machine, tensors-only unpickler included."""
    from model.official.importer import read_release_file

    path = tmp_path / "cuda.pth"
    save_release_file(path, {"a.weight": torch.arange(4.0)})
    raw = path.read_bytes()
    assert raw.count(b"ctorch\nFloatStorage\n") == 1 and raw.count(b"U\x03cpu") == 1
    path.write_bytes(raw.replace(b"ctorch\nFloatStorage\n", b"ctorch.cuda\nFloatStorage\n")
                     .replace(b"U\x03cpu", b"U\x06cuda:0"))
    obj = read_release_file(path)
    assert obj["epoch"] == 13 and torch.equal(obj["model"]["a.weight"], torch.arange(4.0))
    assert obj["model"]["a.weight"].device.type == "cpu"


def test_import_writes_a_project_checkpoint(pair):
    ckpt = pair["ckpt"]
    assert ckpt["config"]["preset"] == "official-tiny" and ckpt["config"]["architecture"] == "official"
    assert ckpt["epoch"] == 13 and ckpt["source"]["file"] == "stereo_rcnn_12_6477.pth"
    assert isinstance(pair["model"], OfficialStereoRCNN)
    for k, v in pair["state"].items():
        assert torch.equal(pair["model"].state_dict()[k], v), k


def test_backbone_features_match(pair):
    m, ref = pair["model"], pair["ref"]
    with torch.no_grad():
        feats = m.features(torch.cat([pair["left"], pair["right"]]))
    assert [tuple(f.shape[-2:]) for f in feats] == [(24, 80), (12, 40), (6, 20), (3, 10), (2, 5)]
    for ours, left, right in zip(feats, ref["features_left"], ref["features_right"]):
        close(ours[:1], left)
        close(ours[1:], right)


@pytest.fixture(scope="module")
def stages(pair):
    m = pair["model"]
    with torch.no_grad():
        feats = m.features(torch.cat([pair["left"], pair["right"]]))
        fl, fr = [f[:1] for f in feats], [f[1:] for f in feats]
        scores, deltas, anchors = m.rpn(fl, fr)
        rois_l, rois_r = m.proposals(scores, deltas, anchors, (H, W))
        head = m.box_head(fl, fr, rois_l, rois_r, H)
        kpts = m.keypoint_logits(fl, rois_l, H)
        det = m.postprocess(head, fl, rois_l, rois_r, (H, W))
        full, _ = m(pair["left"], pair["right"])
    return dict(scores=scores, deltas=deltas, anchors=anchors, rois_l=rois_l, rois_r=rois_r, head=head,
                kpts=kpts, det=det, full=full[0])


def test_rpn_outputs_match(pair, stages):
    ref = pair["ref"]
    close(stages["anchors"], ref["anchors"])
    close(stages["scores"], ref["rpn_scores"])
    close(stages["deltas"], ref["rpn_deltas"])


def test_proposals_match(pair, stages):
    ref = pair["ref"]
    n = ref["num_proposals"]
    assert n == 300 and stages["rois_l"].shape[0] == n
    close(stages["rois_l"], ref["rois_left"][:n, 1:])
    close(stages["rois_r"], ref["rois_right"][:n, 1:])


def test_head_outputs_match(pair, stages):
    ref, head = pair["ref"], stages["head"]
    for key in ("cls_prob", "bbox_pred", "dim_orien"):
        close(head[key], ref[key][: head[key].shape[0]])


def test_keypoints_match(pair, stages):
    ref, logits = pair["ref"], stages["kpts"]
    n = logits.shape[0]
    close(torch.softmax(logits[:, :4].reshape(n, -1), 1), ref["kpts_prob"][:n])
    close(torch.softmax(logits[:, 4], 1), ref["left_prob"][:n])
    close(torch.softmax(logits[:, 5], 1), ref["right_prob"][:n])


def test_detections_match_test_net(pair, stages):
    rd, det = pair["ref"]["detections"], stages["det"]
    assert det["scores"].shape[0] == rd["scores"].shape[0] > 10
    close(det["scores"], rd["scores"])
    close(det["boxes_left"], rd["boxes_left"])
    close(det["boxes_right"], rd["boxes_right"])
    whl = rd["dim_whl"]
    close(det["dimensions"], torch.stack([whl[:, 1], whl[:, 0], whl[:, 2]], 1))  # (h, w, l)
    close(det["alpha"], rd["alpha"])
    close(det["keypoint_u"], rd["kpts_u"])
    close(det["boundary_u"], rd["border_u"])
    close(det["keypoint_score"], rd["max_prob"])
    mapped = torch.tensor(RELEASE_TO_PROJECT_CORNER)[rd["kpts_type"]]
    assert torch.equal(det["keypoint_corner"], mapped)
    # forward() is the stages chained
    for key, value in stages["full"].items():
        assert torch.equal(value, det[key]), key


def test_release_corner_order_maps_to_the_project_convention():
    """The release's bottom corners (kitti_utils.read_obj_data: yaw ry + pi/2, (w, l) halves
    (-,-), (-,+), (+,+), (+,-)) are geometry.boxes3d's corners RELEASE_TO_PROJECT_CORNER."""
    rng = np.random.default_rng(0)
    for _ in range(5):
        pos, (h, w, l), ry = rng.normal(size=3), rng.uniform(1, 4, size=3), rng.uniform(-np.pi, np.pi)
        o = ry + np.pi / 2
        rot = np.array([[np.cos(o), 0, np.sin(o)], [0, 1, 0], [-np.sin(o), 0, np.cos(o)]])
        release = [pos + rot @ np.array([sx * w, 0, sz * l]) / 2 for sx, sz in ((-1, -1), (-1, 1), (1, 1), (1, -1))]
        ours = corners_from_boxes(pos[None], np.array([[h, w, l]]), np.array([ry]))[0]
        for k, corner in enumerate(release):
            np.testing.assert_allclose(ours[RELEASE_TO_PROJECT_CORNER[k]], corner, atol=1e-9)


def _tiny_release_state() -> dict:
    return randomize(ReleaseStereoRCNN(**TINY_WIDTHS), seed=3)


@pytest.mark.parametrize("change, needle", [
    ("missing", "missing key 'RCNN_top.3.bias'"),
    ("extra", "extra key 'RCNN_extra.weight'"),
    ("shape", "key 'RCNN_bbox_pred.weight' has shape [6, 64], expected [12, 64]"),
])
def test_import_refuses_a_file_that_is_not_the_network(tmp_path, capsys, change, needle):
    state = _tiny_release_state()
    if change == "missing":
        del state["RCNN_top.3.bias"]
    elif change == "extra":
        state["RCNN_extra.weight"] = torch.zeros(3)
    else:
        state["RCNN_bbox_pred.weight"] = torch.zeros(6, 64)
    save_release_file(tmp_path / "bad.pth", state)
    code = main(["import-official", "--checkpoint", str(tmp_path / "bad.pth"), "--out", str(tmp_path / "o.pt"),
                 "--preset", "official-tiny"])
    err = capsys.readouterr().err
    assert code == 2 and needle in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o.pt").exists()


def test_import_cli_writes_a_checkpoint(tmp_path, capsys):
    save_release_file(tmp_path / "ok.pth", _tiny_release_state())
    code = main(["import-official", "--checkpoint", str(tmp_path / "ok.pth"), "--out", str(tmp_path / "o.pt"),
                 "--preset", "official-tiny"])
    assert code == 0, capsys.readouterr().err
    model, cfg, _ = load_checkpoint(tmp_path / "o.pt")
    assert cfg.name == "official-tiny" and isinstance(model, OfficialStereoRCNN)


def test_export_metadata_names_the_imported_file(tmp_path, monkeypatch):
    """An exported official graph carries the release file's name and sha256 in its training
    record (what the service's /model reports), so a served model says which weights it holds.
    The ONNX conversion itself is stubbed: it takes minutes and is not what is checked here."""
    import export.onnx_export as onnx_export

    save_release_file(tmp_path / "stereo_rcnn_12_6477.pth", _tiny_release_state())
    rec = import_official(tmp_path / "stereo_rcnn_12_6477.pth", tmp_path / "o.pt", preset="official-tiny")
    seen = {}
    monkeypatch.setattr(onnx_export, "export_model", lambda model, cfg, out, **kw: seen.update(kw) or {})
    onnx_export.export_checkpoint(tmp_path / "o.pt", tmp_path / "o.onnx")
    source = seen["training"]["source"]
    assert source["file"] == "stereo_rcnn_12_6477.pth" and source["sha256"] == rec["sha256"]
    assert seen["training"]["epoch"] == 13
    meta = onnx_export.build_metadata(get_preset("official-tiny"), seen["training"])
    assert json.loads(meta["stereo_rcnn.training"])["source"]["sha256"] == rec["sha256"]


def test_import_of_a_non_checkpoint_is_a_one_line_error(tmp_path, capsys):
    (tmp_path / "junk.pth").write_bytes(b"not a pickle at all")
    code = main(["import-official", "--checkpoint", str(tmp_path / "junk.pth"), "--out", str(tmp_path / "o.pt")])
    err = capsys.readouterr().err
    assert code == 2 and "cannot read" in err and len(err.strip().splitlines()) == 1


def test_official_model_is_inference_only():
    model = build_model(get_preset("official-tiny"))
    x = torch.zeros(1, 3, 64, 96)
    with pytest.raises(ValueError, match="inference-only"):
        model.train()(x, x)
    with pytest.raises(ValueError, match="one stereo pair"):
        model.eval()(torch.zeros(2, 3, 64, 96), torch.zeros(2, 3, 64, 96))


def test_paper_preset_normalises_like_torchvision():
    """The paper preset's backbone starts from torchvision's ImageNet weights: RGB / 255, minus
    the ImageNet mean, over its std (it used to get BGR minus the Caffe means)."""
    cfg = get_preset("paper")
    assert cfg.normalization == "imagenet_rgb"
    transform = build_model(get_preset("tiny")).transform  # caffe_bgr, as the embedded model was trained
    from model.stereo_rcnn import StereoTransform

    paper = StereoTransform(cfg.pixel_mean_bgr, cfg.normalization, cfg.pixel_mean_rgb, cfg.pixel_std_rgb)
    img = torch.rand(1, 3, 4, 5) * 255
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    torch.testing.assert_close(paper(img), (img / 255 - mean) / std, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(transform(img), img.flip(1) - MEANS_BGR)
    assert set(paper.state_dict()) == {"pixel_mean_bgr"}  # old checkpoints load unchanged


def test_each_roi_is_pooled_on_its_own_release_level():
    """The per-level pyramid pooling equals pooling every box on every level and keeping its own
    level's result (the static-shape form exported before), with a level that gets no box and with
    no box at all."""
    from model.official.ops import pyramid_roi_align, release_roi_align, roi_levels

    torch.manual_seed(0)
    image_h = 600
    feats = [torch.randn(1, 3, image_h // s, 800 // s) for s in (4, 8, 16, 32)]
    boxes = torch.tensor([[5.0, 5, 60, 50], [10, 10, 300, 250], [20, 20, 80, 70], [40, 20, 50, 30]])
    levels = roi_levels(boxes)
    assert 1 < len(set(levels.tolist())) < 4  # more than one level, and some level is empty
    every_level = torch.stack([release_roi_align(f[0], boxes, 7, f.shape[2] / image_h) for f in feats])
    expected = every_level[levels, torch.arange(len(boxes))]
    out = pyramid_roi_align(feats, boxes, image_h, 7)
    assert tuple(out.shape) == (4, 3, 7, 7)
    torch.testing.assert_close(out, expected, rtol=0, atol=0)
    assert tuple(pyramid_roi_align(feats, torch.zeros((0, 4)), image_h, 7).shape) == (0, 3, 7, 7)
