"""`stereo-rcnn fit-confidence`: fitted on labelled frames, carried in the ONNX metadata, used by
the Detector (score_3d, the KITTI score); the metadata writer; bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

import service
from tests.support.service import app_client, detect_files
from geometry.pipeline.confidence import FEATURES, META_KEY, confidence_features, n_weights
from geometry.kitti.dataset import KittiFolder
from geometry.synth.dataset import generate_dataset
from service.inference.backends import ModelError
from service.inference.backends.onnx_meta import parse_metadata, with_metadata
from service.inference.detector import Detector
from service.inference.results import result_kitti_text
from stereo_rcnn.cli import main

MODEL = Path(service.__file__).parent / "models" / "default.onnx"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("confidence_cli")
    generate_dataset(out, 8, seed=44, val_fraction=0.0, progress=False)
    return out


@pytest.fixture(scope="module")
def fitted(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("confidence_model") / "m.onnx"
    assert main(["fit-confidence", "--model", str(MODEL), "--data", str(dataset), "--out", str(out),
                 "--target-iou", "0.5", "--threads", "1", "--no-progress", "--model-version", "7.7.7"]) == 0
    return out


def test_fit_writes_the_model_with_its_confidence(fitted, dataset, tmp_path):
    meta = parse_metadata(fitted.read_bytes())
    doc = json.loads(meta[META_KEY])
    assert doc["features"] == list(FEATURES) and len(doc["weights"]) == len(FEATURES)
    assert doc["target_iou"] == 0.5 and doc["fitted_on"]["frames"] == 8
    assert doc["fitted_on"]["boxes"] > doc["fitted_on"]["positives"] >= 20
    # everything else is the packaged model's, byte for byte in its values
    original = parse_metadata(MODEL.read_bytes())
    assert meta["stereo_rcnn.version"] == "7.7.7"
    assert {k: v for k, v in meta.items() if k not in (META_KEY, "stereo_rcnn.version")} == {
        k: v for k, v in original.items() if k not in (META_KEY, "stereo_rcnn.version")}
    stripped = tmp_path / "plain.onnx"  # the packaged model without a confidence, whether it has one or not
    stripped.write_bytes(with_metadata(MODEL.read_bytes(), {META_KEY: None}))
    plain, rescored = Detector(stripped, intra_op_threads=1), Detector(fitted, intra_op_threads=1)
    assert plain.info.confidence_3d is None and rescored.info.public()["confidence_3d"]["target_iou"] == 0.5
    folder = KittiFolder(dataset)
    fid = folder.split_ids("train")[0]
    left, right, stereo = folder.read_left(fid), folder.read_right(fid), folder.calib(fid).stereo
    a, b = plain.detect(left, right, stereo), rescored.detect(left, right, stereo)
    assert a.objects.score_3d is None
    valid = b.objects.valid
    assert valid.any() and np.all((b.objects.score_3d[valid] > 0) & (b.objects.score_3d[valid] < 1))
    # the alignment's own numbers are features of the aligned rows
    x = confidence_features(b.detections, b.objects, stereo, b.image_size, rescored.silhouette)
    aligned = b.objects.aligned & valid
    assert aligned.any()
    for name in ("alignment_cost", "alignment_pixels"):
        assert np.all(x[aligned, FEATURES.index(name)] > 0), name
    # the same boxes; the KITTI lines carry the 3D confidence as their score when asked to
    np.testing.assert_allclose(a.objects.location[valid], b.objects.location[valid])
    def kitti_scores(kind):
        return [float(line.split()[-1]) for line in result_kitti_text(b, rescored.info, kind).splitlines()]
    np.testing.assert_allclose(kitti_scores("3d"), b.objects.score_3d[valid], atol=1e-4)
    np.testing.assert_allclose(kitti_scores("detection"), b.detections.scores[valid], atol=1e-4)
    # fitted on aligned results: without the alignment there is no 3D confidence
    assert rescored.detect(left, right, stereo, align=False).objects.score_3d is None


def test_fit_with_interactions_writes_153_weights_that_the_detector_uses(dataset, tmp_path):
    out = tmp_path / "i.onnx"
    assert main(["fit-confidence", "--model", str(MODEL), "--data", str(dataset), "--out", str(out), "--interactions",
                 "--target-iou", "0.5", "--threads", "1", "--no-progress"]) == 0
    doc = json.loads(parse_metadata(out.read_bytes())[META_KEY])
    assert doc["interactions"] is True and len(doc["weights"]) == n_weights(True) > len(FEATURES)
    folder = KittiFolder(dataset)
    fid = folder.split_ids("train")[0]
    result = Detector(out, intra_op_threads=1).detect(folder.read_left(fid), folder.read_right(fid),
                                                     folder.calib(fid).stereo)
    valid = result.objects.valid
    assert valid.any() and np.all((result.objects.score_3d[valid] > 0) & (result.objects.score_3d[valid] < 1))


@pytest.mark.parametrize("choice, field", [([], "score_3d"), (["--kitti-score", "3d"], "score_3d"),
                                           (["--kitti-score", "detection"], "score")])
def test_predict_writes_the_3d_confidence_by_default(fitted, dataset, tmp_path, choice, field):
    out = tmp_path / "p"
    assert main(["predict", "--model", str(fitted), "--data", str(dataset), "--split", "train", "--limit", "2",
                 "--out", str(out), "--threads", "1", *choice]) == 0
    n = 0
    for txt in sorted(out.glob("*.txt")):
        doc = json.loads(txt.with_suffix(".json").read_text())
        scores = [float(line.split()[-1]) for line in txt.read_text().splitlines()]
        assert scores == pytest.approx([o[field] for o in doc["objects"]], abs=1e-4)
        n += len(scores)
    assert n > 0


def test_predict_kitti_score_3d_needs_an_exported_model(dataset, tmp_path, capsys):
    assert main(["predict", "--checkpoint", str(tmp_path / "c.pt"), "--data", str(dataset), "--out",
                 str(tmp_path / "p"), "--kitti-score", "3d"]) == 2
    assert "--kitti-score 3d needs" in capsys.readouterr().err


def test_metadata_writer_replaces_one_key_and_keeps_a_loadable_graph(tmp_path):
    data = MODEL.read_bytes()
    once = with_metadata(data, {"stereo_rcnn.version": "9.9.9", "stereo_rcnn.extra": "x"})
    twice = with_metadata(once, {"stereo_rcnn.extra": "y"})
    meta = parse_metadata(twice)
    assert meta["stereo_rcnn.version"] == "9.9.9" and meta["stereo_rcnn.extra"] == "y"
    session = ort.InferenceSession(twice, providers=["CPUExecutionProvider"])
    props = session.get_modelmeta().custom_metadata_map
    assert props["stereo_rcnn.extra"] == "y" and props["stereo_rcnn.name"] == parse_metadata(data)["stereo_rcnn.name"]
    assert with_metadata(data, {}) == data
    assert "stereo_rcnn.extra" not in parse_metadata(with_metadata(twice, {"stereo_rcnn.extra": None}))


def test_an_unusable_confidence_in_the_metadata_fails_at_load(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(with_metadata(MODEL.read_bytes(), {META_KEY: json.dumps({"features": ["bias"], "weights": [1.0]})}))
    with pytest.raises(ModelError, match="confidence_3d"):
        Detector(bad, intra_op_threads=1)


def test_fit_confidence_bad_input_exits_2(dataset, tmp_path, capsys):
    out = str(tmp_path / "m.onnx")
    base = ["fit-confidence", "--model", str(MODEL), "--data", str(dataset), "--no-progress", "--threads", "1"]
    assert main(base + ["--out", out, "--limit", "1"]) == 2                   # too few boxes to fit
    assert main(base + ["--out", out, "--target-iou", "1.5"]) == 2
    assert main(base + ["--out", str(tmp_path / "none" / "m.onnx")]) == 2
    assert main(["fit-confidence", "--model", str(MODEL), "--data", str(tmp_path), "--out", out]) == 2
    assert main(["fit-confidence", "--model", str(tmp_path / "none.onnx"), "--data", str(dataset), "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 5 and all(line.startswith("stereo-rcnn fit-confidence: error:") for line in err)
    assert "need at least 20 boxes" in err[0]
    assert not Path(out).exists() and not list(tmp_path.glob("*.part"))


def test_detect_endpoint_and_cli_score_kitti_lines_by_the_3d_confidence_by_default(tmp_path, capsys):
    demo = MODEL.parent.parent / "demo"
    left, right, calib = ((demo / n).read_bytes() for n in ("left.png", "right.png", "calib.txt"))
    files = lambda: detect_files(left, right, calib.decode())  # noqa: E731
    with app_client(MODEL) as client:
        doc = client.post("/detect", files=files()).json()
        assert doc["objects"] and all(0 <= o["score_3d"] < 1 for o in doc["objects"])
        last_field = lambda text: [float(line.split()[-1]) for line in text.splitlines()]  # noqa: E731
        plain = last_field(client.post("/detect?format=kitti&kitti_score=detection", files=files()).text)
        ranked = last_field(client.post("/detect?format=kitti&kitti_score=3d", files=files()).text)
        assert plain == pytest.approx([o["score"] for o in doc["objects"]], abs=1e-4)
        assert ranked == pytest.approx([o["score_3d"] for o in doc["objects"]], abs=1e-4)
        assert plain != ranked
        assert last_field(client.post("/detect?format=kitti", files=files()).text) == ranked  # the default
        bad = client.post("/detect?format=kitti&kitti_score=2d", files=files())
        assert bad.status_code == 422 and "kitti_score" in bad.text
    out = tmp_path / "k.txt"
    assert main(["detect", "--left", str(demo / "left.png"), "--right", str(demo / "right.png"), "--calib",
                 str(demo / "calib.txt"), "--format", "kitti", "--threads", "1", "-o", str(out)]) == 0
    assert last_field(out.read_text()) == pytest.approx(ranked, abs=1e-4)  # the default
    assert main(["detect", "--left", str(demo / "left.png"), "--right", str(demo / "right.png"), "--calib",
                 str(demo / "calib.txt"), "--format", "kitti", "--kitti-score", "detection", "--threads", "1",
                 "-o", str(out)]) == 0
    assert last_field(out.read_text()) == pytest.approx(plain, abs=1e-4)
