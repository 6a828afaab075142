"""model.train / model.predict through the CLI: checkpoints, resume, log, KITTI result files, bad input."""

from __future__ import annotations

import json
import math

import pytest
import torch

from model.data.synth import SynthSettings, generate_dataset
from stereo_rcnn.cli import main

CHECKPOINT_KEYS = {"model", "config", "optimizer", "epoch", "step", "uncertainty", "metrics"}


@pytest.fixture(scope="module")
def small_synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth_small")
    generate_dataset(root, 4, seed=5, val_fraction=0.5, progress=False, overwrite=True,
                     settings=SynthSettings(image_scale=0.3, max_objects=5, z_range_m=(5.0, 25.0)))
    return root


@pytest.fixture(scope="module")
def trained_run(small_synth, tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    rc = main(["train", "--data", str(small_synth), "--preset", "tiny", "--out", str(run), "--iters", "2",
               "--log-every", "1", "--train-split", "all", "--val-every", "2", "--device", "cpu"])
    assert rc == 0
    return run


def test_checkpoint_holds_the_design_dict(trained_run):
    ckpt = torch.load(trained_run / "last.pt", map_location="cpu", weights_only=False)
    assert set(ckpt) == CHECKPOINT_KEYS
    assert ckpt["step"] == 2 and ckpt["config"]["preset"] == "tiny"
    assert set(ckpt["uncertainty"]) == {"rpn_cls", "rpn_box", "rcnn_cls", "rcnn_box", "viewpoint", "dimensions",
                                        "keypoints"}
    assert "Car" in ckpt["metrics"]                     # validation ran through geometry.kitti_eval
    assert (trained_run / "step_0000002.pt").is_file()
    assert not list(trained_run.glob("*.tmp"))
    lines = [json.loads(x) for x in (trained_run / "log.jsonl").read_text().splitlines()]
    train_lines = [x for x in lines if x["type"] == "train"]
    assert [x["step"] for x in train_lines] == [1, 2]
    assert all(x["loss"] == x["loss"] for x in train_lines)  # finite, not NaN
    assert any(x["type"] == "val" and "R40" in x["metrics"]["Car"] for x in lines)


def test_resume_continues_from_last_checkpoint(trained_run, small_synth):
    rc = main(["train", "--data", str(small_synth), "--preset", "tiny", "--out", str(trained_run), "--iters", "3",
               "--resume", "--train-split", "all", "--log-every", "1"])
    assert rc == 0
    ckpt = torch.load(trained_run / "last.pt", map_location="cpu", weights_only=False)
    assert ckpt["step"] == 3
    lines = [json.loads(x) for x in (trained_run / "log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if x["type"] == "train"] == [1, 2, 3]


def test_predict_writes_kitti_files_and_records(trained_run, small_synth, tmp_path):
    out = tmp_path / "pred"
    rc = main(["predict", "--checkpoint", str(trained_run / "last.pt"), "--data", str(small_synth), "--split", "all",
               "--out", str(out), "--no-align", "--score-threshold", "0.0"])
    assert rc == 0
    txts = sorted(out.glob("*.txt"))
    assert [p.stem for p in txts] == ["000000", "000001", "000002", "000003"]
    for p in txts:
        lines = p.read_text().splitlines()
        assert all(len(line.split()) == 16 for line in lines)
        record = json.loads(p.with_suffix(".json").read_text())
        assert record["frame_id"] == p.stem and len(record["objects"]) == len(lines)
        assert all("box_right" in o and "keypoints" in o for o in record["objects"])


def test_predict_writes_empty_files_when_nothing_is_found(trained_run, small_synth, tmp_path):
    out = tmp_path / "pred_empty"
    rc = main(["predict", "--checkpoint", str(trained_run / "last.pt"), "--data", str(small_synth), "--split", "val",
               "--out", str(out), "--no-align", "--score-threshold", "1.01"])
    assert rc == 0
    txts = sorted(out.glob("*.txt"))
    assert txts and all(p.read_text() == "" for p in txts)
    assert all(json.loads(p.with_suffix(".json").read_text())["objects"] == [] for p in txts)


def test_bad_input_exits_2(small_synth, tmp_path, capsys):
    assert main(["train", "--data", str(tmp_path / "missing"), "--preset", "tiny", "--out", str(tmp_path / "r"),
                 "--iters", "1"]) == 2
    assert main(["train", "--data", str(small_synth), "--preset", "huge", "--out", str(tmp_path / "r"),
                 "--iters", "1"]) == 2
    assert main(["train", "--data", str(small_synth), "--preset", "tiny", "--out", str(tmp_path / "r2"),
                 "--iters", "1", "--resume"]) == 2
    bad = tmp_path / "bad.pth"
    torch.save({"conv1.weight": torch.zeros(1)}, bad)
    assert main(["train", "--data", str(small_synth), "--preset", "tiny", "--out", str(tmp_path / "r3"),
                 "--iters", "1", "--train-split", "all", "--backbone-weights", str(bad)]) == 2
    assert main(["predict", "--checkpoint", str(tmp_path / "nope.pt"), "--data", str(small_synth),
                 "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 5


def test_empty_validation_split_fails_before_training(small_synth, tmp_path, capsys):
    empty = tmp_path / "empty.txt"
    empty.write_text("")
    out = tmp_path / "r_empty"
    assert main(["train", "--data", str(small_synth), "--preset", "tiny", "--out", str(out), "--iters", "1",
                 "--train-split", "all", "--val-every", "1", "--val-split", str(empty)]) == 2
    assert "has no frames" in capsys.readouterr().err
    assert not (out / "last.pt").exists()  # nothing was trained


def test_bf16_training_keeps_fp32_weights_and_finite_losses(small_synth, tmp_path):
    run = tmp_path / "bf16"
    rc = main(["train", "--data", str(small_synth), "--preset", "tiny", "--out", str(run), "--iters", "2",
               "--log-every", "1", "--train-split", "all", "--device", "cpu", "--precision", "bf16"])
    assert rc == 0
    ckpt = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    assert set(ckpt) == CHECKPOINT_KEYS and ckpt["step"] == 2
    assert all(v.dtype in (torch.float32, torch.int64) and v.is_contiguous() for v in ckpt["model"].values())
    lines = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert all(math.isfinite(x["loss"]) for x in lines if x["type"] == "train")
