"""export.onnx_export and `stereo-rcnn export --check`: one opset-18 graph, the contract's inputs,
outputs and metadata, identical detections to PyTorch (trained tiny model, several image sizes,
no detection), runnable in an install without torch."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import onnx
import pytest
import torch

from export.onnx_export import read_metadata
from export.parity import check_parity, default_check_pairs, network_inputs
from geometry.detections import OUTPUT_NAMES
from model.config import config_from_dict
from geometry.synth.render import render_frame
from geometry.synth.settings import SynthSettings
from model.checkpoint import load_checkpoint

INT64_OUTPUTS = {"labels", "keypoint_corner"}
TRAILING = {"boxes_left": [4], "boxes_right": [4], "dimensions": [3], "boundary_u": [2],
            "projected_boxes_left": [4], "projected_boxes_right": [4]}


def test_cli_export_with_check_succeeds(exported) -> None:
    assert exported["rc"] == 0
    check = exported["record"]["check"]
    assert check["ok"]
    assert len({(p["height"], p["width"]) for p in check["pairs"]}) >= 2
    # the trained model finds objects on the synthetic pairs, and one case has none on either side
    assert any(p["num_torch"] > 0 for p in check["pairs"])
    assert any(p["num_torch"] == 0 and p["num_onnx"] == 0 for p in check["pairs"])


def test_graph_interface(exported) -> None:
    proto = onnx.load(str(exported["fp32"]))
    onnx.checker.check_model(proto)
    assert [o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")] == [18]
    assert {n.domain for n in proto.graph.node} <= {"", "ai.onnx"}
    ops = {n.op_type for n in proto.graph.node}
    assert {"RoiAlign", "NonMaxSuppression", "TopK"} <= ops
    inputs = {v.name: v.type.tensor_type for v in proto.graph.input}
    assert list(inputs) == ["left", "right"]
    for t in inputs.values():
        assert t.elem_type == onnx.TensorProto.FLOAT
        dims = [d.dim_value or d.dim_param for d in t.shape.dim]
        assert dims == [1, 3, "height", "width"]
    outputs = [(v.name, v.type.tensor_type) for v in proto.graph.output]
    assert [name for name, _ in outputs] == list(OUTPUT_NAMES)
    for name, t in outputs:
        want = onnx.TensorProto.INT64 if name in INT64_OUTPUTS else onnx.TensorProto.FLOAT
        assert t.elem_type == want, name
        dims = [d.dim_value or d.dim_param for d in t.shape.dim]
        assert dims == ["num_detections", *TRAILING.get(name, [])], name


def test_metadata(exported) -> None:
    meta = read_metadata(exported["fp32"])
    _, cfg, ckpt = load_checkpoint(exported["checkpoint"])
    assert config_from_dict(json.loads(meta["stereo_rcnn.config"])) == cfg
    assert json.loads(meta["stereo_rcnn.config"])["preset"] == "tiny"
    assert json.loads(meta["stereo_rcnn.classes"]) == ["Car"]
    policy = json.loads(meta["stereo_rcnn.input_policy"])
    assert policy == {"scale": 0.5, "short_side": None, "max_side": None, "pad_multiple": 32,
                      "color": "RGB", "range": [0, 255]}
    assert json.loads(meta["stereo_rcnn.dimension_priors"]) == {"Car": list(cfg.dimension_priors[0])}
    # train measured the box silhouette on its labels; export carries it (service/inference/detector.py reads it)
    silhouette = json.loads(meta["stereo_rcnn.box_silhouette"])
    assert cfg.box_silhouette is not None and silhouette == {"Car": list(cfg.box_silhouette[0])}
    training = json.loads(meta["stereo_rcnn.training"])
    assert training["step"] == ckpt["step"] > 0 and training["epoch"] == ckpt["epoch"]
    assert training["metrics"] == ckpt["metrics"]
    assert "exporter" in meta["stereo_rcnn.exporter_version"] and "opset 18" in meta["stereo_rcnn.exporter_version"]
    assert meta["stereo_rcnn.name"] == "stereo-rcnn-tiny"
    assert meta["stereo_rcnn.version"]


def test_parity_on_more_sizes_including_tiny_images(exported) -> None:
    """Sizes the check does not use, down to one where the coarse levels hold fewer anchors than
    the pre-NMS top-k (TopK must clamp k to the anchors there)."""
    model, cfg, _ = load_checkpoint(exported["checkpoint"])
    frame = render_frame(np.random.default_rng(3), SynthSettings(image_scale=0.5))
    pairs = []
    for width, height in ((1242, 375), (400, 240), (200, 150)):
        left = cv2.resize(frame.left, (width, height), interpolation=cv2.INTER_AREA)
        right = cv2.resize(frame.right, (width, height), interpolation=cv2.INTER_AREA)
        # the frame's camera, resized with the image
        pairs.append((f"{width}x{height}", *network_inputs(left, right, cfg, frame.stereo.fx * width / frame.left.shape[1])))
    assert pairs[-1][1].shape[2:] == (96, 128)
    report = check_parity(model, str(exported["fp32"]), pairs, forced_empty=False)
    assert report.ok, report.summary()


def test_check_catches_a_different_graph(exported) -> None:
    """The check can fail: the graph of one model against a perturbed copy of that model."""
    model, cfg, _ = load_checkpoint(exported["checkpoint"])
    with torch.no_grad():
        model.roi_heads.box_head.bbox_pred.bias.add_(0.05)  # shifts every decoded box a little
    report = check_parity(model, str(exported["fp32"]), default_check_pairs(cfg)[:1], forced_empty=False)
    assert report.pairs[0].num_torch > 0
    assert not report.ok


def test_runs_in_an_install_without_torch(exported, tmp_path) -> None:
    _, cfg, _ = load_checkpoint(exported["checkpoint"])
    left, right = default_check_pairs(cfg)[0][1:]
    np.savez(tmp_path / "pair.npz", left=left, right=right)
    script = textwrap.dedent(f"""
        import sys
        sys.modules["torch"] = None  # any import of torch now fails
        import numpy as np, onnxruntime as ort
        pair = np.load({str(tmp_path / "pair.npz")!r})
        for path in ({str(exported["fp32"])!r}, {str(exported["int8"])!r}):
            sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
            out = sess.run(None, {{"left": pair["left"], "right": pair["right"]}})
            print(len(out), out[0].shape[0])
        assert sys.modules["torch"] is None  # nothing replaced the block
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.split()
    assert lines[0] == str(len(OUTPUT_NAMES)) and lines[2] == str(len(OUTPUT_NAMES))


def test_cli_bad_input(tmp_path, capsys, exported) -> None:
    from stereo_rcnn.cli import main

    missing = tmp_path / "none.pt"
    assert main(["export", "--checkpoint", str(missing), "--out", str(tmp_path / "m.onnx")]) == 2
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    assert main(["export", "--checkpoint", str(junk), "--out", str(tmp_path / "m.onnx")]) == 2
    ckpt = str(exported["checkpoint"])
    assert main(["export", "--checkpoint", ckpt, "--out", str(tmp_path / "m.onnx"), "--quantize", "int8"]) == 2
    assert main(["export", "--checkpoint", ckpt, "--out", str(tmp_path / "m.txt")]) == 2
    assert main(["export", "--checkpoint", ckpt, "--out", str(tmp_path / "m.onnx"),
                 "--calibration-data", str(tmp_path)]) == 2
    import torch

    mismatched = torch.load(ckpt, map_location="cpu", weights_only=False)
    mismatched["model"].pop(next(iter(mismatched["model"])))  # a weight missing
    torch.save(mismatched, tmp_path / "mismatched.pt")
    assert main(["export", "--checkpoint", str(tmp_path / "mismatched.pt"), "--out", str(tmp_path / "m.onnx")]) == 2
    err = capsys.readouterr().err
    assert err.count("stereo-rcnn export: error:") == 6 and "do not fit its config" in err
    assert "Traceback" not in err
    assert not (tmp_path / "m.onnx").exists()


@pytest.mark.parametrize("bad", ["missing", "empty"])
def test_calibration_data_errors(bad, tmp_path, exported) -> None:
    from export.quantize import CalibrationDataError, calibration_pairs

    _, cfg, _ = load_checkpoint(exported["checkpoint"])
    folder = tmp_path / "data"
    if bad == "empty":
        (folder / "training" / "image_2").mkdir(parents=True)
    with pytest.raises(CalibrationDataError):
        calibration_pairs(folder, cfg, 4)


def test_silhouette_data_replaces_the_checkpoints_silhouette(exported, tmp_path) -> None:
    """`export --silhouette-data DIR` measures the silhouette on DIR's labels (car bodies: each
    side several % inside the projection) and writes it to the metadata and the record."""
    from geometry.pipeline.silhouette import fit_box_silhouette_folder
    from geometry.synth.dataset import generate_dataset
    from stereo_rcnn.cli import main

    _, cfg, _ = load_checkpoint(exported["checkpoint"])
    cars = tmp_path / "cars"
    generate_dataset(cars, 14, seed=41, val_fraction=0.0, progress=False)
    want, counts = fit_box_silhouette_folder(cars, "train", cfg.classes, progress=False)
    assert counts[0] >= 20 and want[0, 0] > 0.04
    assert cfg.silhouette_array()[0, 0] < 0.04  # the fixture's own (few, small cars) differs
    out, record = tmp_path / "sil.onnx", tmp_path / "record.json"
    assert main(["export", "--checkpoint", str(exported["checkpoint"]), "--out", str(out), "--silhouette-data",
                 str(cars), "--json", str(record)]) == 0
    meta = json.loads(read_metadata(out)["stereo_rcnn.box_silhouette"])
    np.testing.assert_allclose(meta["Car"], want[0])
    assert json.loads(record.read_text())["box_silhouette"]["Car"]["labels"] == counts[0]
    assert config_from_dict(json.loads(read_metadata(out)["stereo_rcnn.config"])).box_silhouette is not None


def test_a_projected_box_model_narrows_its_boxes_inside_the_graph(exported, tmp_path) -> None:
    """A checkpoint with ``box_target="projected"`` exports to a graph whose boxes are the label-box
    model's boxes narrowed by the silhouette in its metadata; replacing the silhouette (`export
    --silhouette-data`) replaces the model's own copy too."""
    from export.onnx_export import replace_silhouette
    from export.parity import make_session, run_onnx, run_torch
    from geometry.pipeline.silhouette import to_label_boxes
    from stereo_rcnn.cli import main

    ckpt = torch.load(exported["checkpoint"], map_location="cpu", weights_only=False)
    own = np.array([[0.07, 0.013, 0.075, 0.04]])
    ckpt["config"] = {**ckpt["config"], "box_target": "projected", "box_silhouette": own.tolist()}
    ckpt["model"] = {k: v for k, v in ckpt["model"].items() if ".projected_pred." not in k}  # one regressor
    projected_ckpt = tmp_path / "projected.pt"
    torch.save(ckpt, projected_ckpt)
    plain_model, cfg, _ = load_checkpoint(exported["checkpoint"])
    left, right = default_check_pairs(cfg)[0][1:]
    plain = run_onnx(make_session(str(exported["fp32"])), left, right)
    assert len(plain) > 0
    out = tmp_path / "projected.onnx"
    assert main(["export", "--checkpoint", str(projected_ckpt), "--out", str(out)]) == 0
    meta = read_metadata(out)
    assert config_from_dict(json.loads(meta["stereo_rcnn.config"])).box_target == "projected"
    np.testing.assert_allclose(json.loads(meta["stereo_rcnn.box_silhouette"])["Car"], own[0], rtol=1e-6)
    dets = run_onnx(make_session(str(out)), left, right)
    for side in ("boxes_left", "boxes_right"):
        np.testing.assert_allclose(getattr(dets, side), to_label_boxes(getattr(plain, side), plain.labels, own),
                                   rtol=1e-4, atol=1e-2)
    np.testing.assert_allclose(dets.keypoint_u, plain.keypoint_u, atol=1e-2)
    # a silhouette of zeros (what too few labels fit) in place of the checkpoint's: no narrowing left
    model, projected_cfg, _ = load_checkpoint(projected_ckpt)
    new_cfg = replace_silhouette(model, projected_cfg, np.zeros((1, 4)))
    assert new_cfg.box_silhouette == ((0.0, 0.0, 0.0, 0.0),)
    np.testing.assert_allclose(run_torch(model, left, right).boxes_left, run_torch(plain_model, left, right).boxes_left,
                               atol=1e-4)
