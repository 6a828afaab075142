"""model.training.train / model.predict through the CLI (stereo_rcnn/commands/train.py, predict.py): checkpoints, resume, log, KITTI result files, bad input."""

from __future__ import annotations

import json
from pathlib import Path
import math

import pytest
import torch

from geometry.synth.dataset import generate_dataset
from geometry.synth.settings import SynthSettings
from stereo_rcnn.cli import main
from tests.support import REPO

CHECKPOINT_KEYS = {"model", "config", "optimizer", "epoch", "step", "uncertainty", "metrics", "run"}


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
    # every registered loss (a label-box run never trains rcnn_box_projected: it stays at 0)
    assert set(ckpt["uncertainty"]) == {"rpn_cls", "rpn_box", "rcnn_cls", "rcnn_box", "viewpoint", "dimensions",
                                        "keypoints", "rcnn_box_projected"}
    assert ckpt["uncertainty"]["rcnn_box_projected"] == 0.0 and ckpt["uncertainty"]["rcnn_box"] != 0.0
    assert "Car" in ckpt["metrics"]                     # validation ran through geometry.eval.kitti_eval
    assert (trained_run / "step_0000002.pt").is_file()
    assert not list(trained_run.glob("*.tmp"))
    lines = [json.loads(x) for x in (trained_run / "log.jsonl").read_text().splitlines()]
    train_lines = [x for x in lines if x["type"] == "train"]
    assert [x["step"] for x in train_lines] == [1, 2]
    assert all(math.isfinite(x["loss"]) for x in train_lines)  # neither NaN nor inf
    assert ckpt["run"] == {"precision": "fp32", "total_steps": 2, "seed": 0}
    assert all(math.isfinite(v) for v in ckpt["uncertainty"].values())
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values() if v.is_floating_point())
    assert any(x["type"] == "val" and "R40" in x["metrics"]["Car"] for x in lines)


def _train(data, out, *extra):
    return main(["train", "--data", str(data), "--preset", "tiny", "--out", str(out), "--train-split", "all",
                 "--device", "cpu", "--log-every", "1", "--threads", "1", *extra])


def _weights(run):
    ckpt = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    return ckpt, ckpt["model"]


def test_resume_continues_from_last_checkpoint(small_synth, tmp_path):
    """2 steps + resume + 1 step give the very weights, moments, uncertainties and losses of 3 steps
    in one run (CPU, one thread, seed 0). SGD: its schedule does not depend on the run length. The 4
    frames make a 4-iteration epoch, so the resume lands mid-epoch and must skip the frames seen."""
    threads = torch.get_num_threads()
    try:
        assert _train(small_synth, tmp_path / "straight", "--iters", "3", "--optimizer", "sgd") == 0
        assert _train(small_synth, tmp_path / "split", "--iters", "2", "--optimizer", "sgd") == 0
        assert _train(small_synth, tmp_path / "split", "--iters", "3", "--resume") == 0
    finally:
        torch.set_num_threads(threads)
    a, wa = _weights(tmp_path / "straight")
    b, wb = _weights(tmp_path / "split")
    assert a["step"] == b["step"] == 3 and a["epoch"] == b["epoch"]
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    assert a["uncertainty"] == b["uncertainty"]
    moments = [(x["momentum_buffer"], y["momentum_buffer"])
               for x, y in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values())]
    assert moments and all(torch.equal(x, y) for x, y in moments)
    lines = [json.loads(x) for x in (tmp_path / "split" / "log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if x["type"] == "train"] == [1, 2, 3]
    assert [x for x in lines if x["type"] == "resume"] == [
        {"type": "resume", "step": 2, "changes": {"total_steps": [2, 3]}}]
    straight = [json.loads(x) for x in (tmp_path / "straight" / "log.jsonl").read_text().splitlines()]
    assert [x["loss"] for x in straight] == [x["loss"] for x in lines if x["type"] == "train"]


def test_resume_honours_lr_precision_and_a_longer_schedule(small_synth, tmp_path, capsys):
    from model.config import get_preset, replace
    from model.training.train import lr_at

    run = tmp_path / "r"
    assert _train(small_synth, run, "--iters", "2") == 0
    assert _train(small_synth, run, "--iters", "4", "--resume", "--lr", "0.004", "--precision", "bf16") == 0
    assert "lr 0.002 -> 0.004" in capsys.readouterr().err
    ckpt, _ = _weights(run)
    assert ckpt["config"]["lr"] == 0.004 and ckpt["run"] == {"precision": "bf16", "total_steps": 4, "seed": 0}
    lines = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    resume = [x for x in lines if x["type"] == "resume"]
    assert resume == [{"type": "resume", "step": 2, "changes": {"lr": [0.002, 0.004], "precision": ["fp32", "bf16"],
                                                                   "total_steps": [2, 4]}}]
    # the schedule after the resume: the new base lr over the new length (cosine to 4)
    cfg = get_preset("tiny")
    want = [lr_at(replace(cfg, lr=0.004), s, 4, 4) for s in (2, 3)]
    got = [x["lr"] for x in lines if x["type"] == "train"][2:]
    assert got == pytest.approx(want)
    # without --precision a resume keeps the checkpoint's
    assert _train(small_synth, run, "--iters", "5", "--resume") == 0
    assert _weights(run)[0]["run"]["precision"] == "bf16"


def test_input_scale_for_a_new_run_and_a_fine_tune_at_another_scale(small_synth, tmp_path, capsys):
    """`--input-scale` replaces the preset's resize factor; on --resume it is honoured (a fine-tune
    at another resolution), logged as a change and recorded in the checkpoint; a preset that
    resizes to a short side and out-of-range values are refused in one line."""
    run = tmp_path / "r"
    assert _train(small_synth, run, "--iters", "1", "--input-scale", "0.4") == 0
    assert _weights(run)[0]["config"]["input_scale"] == 0.4
    capsys.readouterr()
    assert _train(small_synth, run, "--iters", "2", "--resume", "--input-scale", "0.6") == 0
    assert "input_scale 0.4 -> 0.6" in capsys.readouterr().err
    ckpt, _ = _weights(run)
    assert ckpt["step"] == 2 and ckpt["config"]["input_scale"] == 0.6
    lines = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [x["changes"] for x in lines if x["type"] == "resume"] == [
        {"input_scale": [0.4, 0.6], "total_steps": [1, 2]}]
    before = (run / "last.pt").read_bytes()
    for bad in ("0", "nan", "-1", "9"):
        assert _train(small_synth, run, "--iters", "3", "--resume", "--input-scale", bad) == 2
    assert main(["train", "--data", str(small_synth), "--preset", "paper", "--out", str(tmp_path / "p"),
                 "--iters", "1", "--input-scale", "0.5", "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 5 and all(e.startswith("stereo-rcnn train: error: --input-scale") for e in err), err
    assert (run / "last.pt").read_bytes() == before


def test_box_target_for_a_new_run_and_a_fine_tune_to_projected_boxes(small_synth, tmp_path, capsys):
    """`--box-target` sets what the box head regresses; on --resume it is honoured (logged as a
    change, recorded in the checkpoint, and the rebuilt model maps its boxes to label form)."""
    from model.config import config_from_dict
    from model.stereo_rcnn import build_model

    run = tmp_path / "r"
    assert _train(small_synth, run, "--iters", "1") == 0
    assert _weights(run)[0]["config"]["box_target"] == "label"
    capsys.readouterr()
    assert _train(small_synth, run, "--iters", "2", "--resume", "--box-target", "projected") == 0
    assert "box_target label -> projected" in capsys.readouterr().err
    ckpt, _ = _weights(run)
    assert ckpt["step"] == 2 and ckpt["config"]["box_target"] == "projected"
    lines = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [x["changes"] for x in lines if x["type"] == "resume"] == [
        {"box_target": ["label", "projected"], "total_steps": [1, 2]}]
    cfg = config_from_dict(ckpt["config"])
    assert build_model(cfg).roi_heads.maps_to_label_boxes
    assert cfg.box_silhouette is not None   # what the mapping uses, fitted at the run's start
    assert _train(small_synth, tmp_path / "n", "--iters", "1", "--box-target", "projected") == 0
    assert _weights(tmp_path / "n")[0]["config"]["box_target"] == "projected"
    with pytest.raises(SystemExit) as exit_info:   # argparse's own one-line error
        _train(small_synth, run, "--iters", "3", "--resume", "--box-target", "amodal")
    assert exit_info.value.code == 2


def test_a_label_run_gains_a_projected_box_regressor_on_resume_and_can_drop_it(small_synth, tmp_path, capsys):
    """`--resume --box-target both` on a label-box checkpoint: the new regressor starts as a copy
    of the label one, its loss as the box loss's weight, and it trains (moves off the copy); back
    to label drops it. A checkpoint from another network still refuses to load."""
    import torch

    from model.training.run_settings import load_weights
    from model.training.options import TrainError
    from model.stereo_rcnn import build_model
    from model.config import config_from_dict, replace

    run = tmp_path / "r"
    assert _train(small_synth, run, "--iters", "1") == 0
    label_ckpt, _ = _weights(run)
    capsys.readouterr()
    assert _train(small_synth, run, "--iters", "3", "--resume", "--box-target", "both") == 0
    err = capsys.readouterr().err
    assert "box_target label -> both" in err and "projected-box regressor" in err
    ckpt, _ = _weights(run)
    assert ckpt["config"]["box_target"] == "both"
    w_label = ckpt["model"]["roi_heads.box_head.bbox_pred.weight"]
    w_proj = ckpt["model"]["roi_heads.box_head.projected_pred.weight"]
    assert w_proj.shape == w_label.shape and not torch.equal(w_proj, w_label)   # trained apart
    assert ckpt["uncertainty"]["rcnn_box_projected"] != 0.0
    lines = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if '"train"' in x]
    assert all("rcnn_box_projected" in x for x in lines[1:]) and "rcnn_box_projected" not in lines[0]

    # a fresh network with the regressor, loaded from the label checkpoint: a copy of bbox_pred
    model = build_model(replace(config_from_dict(label_ckpt["config"]), box_target="both"))
    assert load_weights(model, label_ckpt["model"]) == "added"
    head = model.roi_heads.box_head
    assert torch.equal(head.projected_pred.weight, head.bbox_pred.weight)
    assert load_weights(build_model(config_from_dict(label_ckpt["config"])), ckpt["model"]) == "dropped"
    assert load_weights(build_model(config_from_dict(ckpt["config"])), ckpt["model"]) is None
    with pytest.raises(TrainError, match="do not fit"):
        load_weights(model, {k: v for k, v in ckpt["model"].items() if "cls_score" not in k})

    # the new loss's weight starts as the box loss's, also where a label run stored an untrained 0
    from model.training.run_settings import resumed_log_vars
    names = ("rcnn_box", "rcnn_box_projected", "keypoints")
    stored = {"rcnn_box": -2.0, "rcnn_box_projected": 0.0, "keypoints": 0.5}
    assert resumed_log_vars(names, stored, True) == [-2.0, -2.0, 0.5]
    assert resumed_log_vars(names, stored, False) == [-2.0, 0.0, 0.5]
    assert resumed_log_vars(names, {"rcnn_box": -2.0}, False) == [-2.0, 0.0, 0.0]
    assert label_ckpt["uncertainty"]["rcnn_box_projected"] == 0.0 != label_ckpt["uncertainty"]["rcnn_box"]

    assert _train(small_synth, run, "--iters", "4", "--resume", "--box-target", "label") == 0
    assert "roi_heads.box_head.projected_pred.weight" not in _weights(run)[0]["model"]


def test_resume_refuses_what_it_cannot_honour(small_synth, tmp_path, capsys):
    run = tmp_path / "r"
    assert _train(small_synth, run, "--iters", "2") == 0
    capsys.readouterr()
    before = (run / "last.pt").read_bytes()
    for extra in (["--batch-size", "2"], ["--optimizer", "sgd"], ["--backbone-weights", str(run / "x.pth")],
                  ["--iters", "1"]):
        assert _train(small_synth, run, "--iters", "3", "--resume", *extra) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("stereo-rcnn train: error: --resume:"), err
    assert (run / "last.pt").read_bytes() == before   # nothing was trained or written


def test_lr_schedule_warm_up_cosine_and_sgd_steps():
    from model.config import get_preset, replace
    from model.training.train import lr_at

    cfg = replace(get_preset("tiny"), optimizer="adamw", lr=1.0, warmup_iters=10)
    # linear warm-up from lr/10 (step 0) to lr at step 9, times the cosine factor
    assert lr_at(cfg, 0, 1000, 10) == pytest.approx(0.1 * (0.05 + 0.95 * 0.5 * (1 + math.cos(0.0))))
    assert lr_at(cfg, 4, 10**9, 10) == pytest.approx(0.5, rel=1e-6)
    # cosine: full at the start, half way at the middle, 5 % at the end and after it
    assert lr_at(cfg, 500, 1000, 10) == pytest.approx(0.05 + 0.95 * 0.5)
    assert lr_at(cfg, 1000, 1000, 10) == pytest.approx(0.05)
    assert lr_at(cfg, 1500, 1000, 10) == pytest.approx(0.05)
    lrs = [lr_at(cfg, s, 1000, 10) for s in range(10, 1001)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))        # monotone after the warm-up
    # a longer schedule (a resume with more iterations) stretches the same curve
    assert lr_at(cfg, 500, 2000, 10) == pytest.approx(lr_at(cfg, 250, 1000, 10))
    sgd = replace(cfg, optimizer="sgd", lr_step_epochs=2)
    # x0.1 every 2 epochs of 5 iterations, whatever the run length
    assert [lr_at(sgd, s, 10**6, 5) for s in (9, 10, 19, 20)] == pytest.approx([1.0, 0.1, 0.1, 0.01])
    assert lr_at(sgd, 9, 10, 5) == lr_at(sgd, 9, 10**6, 5) == pytest.approx(1.0)


def test_predict_writes_kitti_files_and_records(tmp_path):
    """With a trained checkpoint (the committed weights behind the default model) on full-size
    synthetic frames, predict writes 16-field lines, one JSON record per line."""
    data = tmp_path / "frames"
    generate_dataset(data, 2, seed=31, val_fraction=1.0, progress=False)
    ckpt = REPO / "checkpoints" / "lite-synthetic-both-30327.fp16.pt"
    out = tmp_path / "pred"
    rc = main(["predict", "--checkpoint", str(ckpt), "--data", str(data), "--split", "val", "--out", str(out)])
    assert rc == 0
    txts = sorted(out.glob("*.txt"))
    assert [p.stem for p in txts] == ["000000", "000001"]
    n_lines = 0
    for p in txts:
        lines = p.read_text().splitlines()
        n_lines += len(lines)
        assert all(len(line.split()) == 16 for line in lines)
        record = json.loads(p.with_suffix(".json").read_text())
        assert record["frame_id"] == p.stem and len(record["objects"]) == len(lines)
        assert all("box_right" in o and "keypoints" in o for o in record["objects"])
        # the document of `predict --model` (geometry.kitti.predictions), the checkpoint's name and version
        assert set(record) == {"frame_id", "objects", "dropped", "image", "model", "timing_ms"}
        assert record["model"]["name"] == f"stereo-rcnn-{record['model']['preset']}"
        assert all(o["corners_left"] is None or len(o["corners_left"]) == 8 for o in record["objects"])
    labels = sum(1 for p in (data / "training" / "label_2").glob("*.txt")
                 for line in p.read_text().splitlines() if line.startswith("Car"))
    assert n_lines >= max(1, labels // 2), f"{n_lines} lines for {labels} labelled cars"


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


def test_a_weights_only_checkpoint_resumes(trained_run, small_synth, tmp_path):
    """scripts/slim_checkpoint.py drops the optimizer and halves the weights; --resume continues
    from it with a fresh optimizer, from its step, with its weights."""
    import subprocess
    import sys
    from pathlib import Path

    run = tmp_path / "slim"
    run.mkdir()
    script = REPO / "scripts" / "slim_checkpoint.py"
    subprocess.run([sys.executable, str(script), str(trained_run / "last.pt"), str(run / "last.pt")], check=True)
    slim = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    assert slim["optimizer"] is None and all(v.dtype != torch.float32 for v in slim["model"].values())
    assert _train(small_synth, run, "--iters", "3", "--resume", "--val-every", "0") == 0
    ckpt, weights = _weights(run)
    assert ckpt["step"] == 3 and ckpt["optimizer"] is not None
    assert all(torch.isfinite(v).all() for v in weights.values() if v.is_floating_point())


def test_time_limit_stops_with_a_resumable_checkpoint(small_synth, tmp_path, capsys):
    """--time-limit stops after the step that crosses it, writes last.pt there (and says so), and
    --resume continues the same schedule to its end."""
    run = tmp_path / "timed"
    assert _train(small_synth, run, "--iters", "3", "--time-limit", "1e-9", "--optimizer", "sgd") == 0
    ckpt, _ = _weights(run)
    assert ckpt["step"] == 1 and ckpt["run"]["total_steps"] == 3
    assert (run / "step_0000001.pt").is_file()
    assert "time limit" in capsys.readouterr().err
    assert _train(small_synth, run, "--iters", "3", "--resume") == 0
    assert _weights(run)[0]["step"] == 3
    for bad in ("0", "-1", "nan"):
        assert _train(small_synth, tmp_path / f"bad{bad}", "--iters", "2", "--time-limit", bad) == 2
    assert "--time-limit" in capsys.readouterr().err


def test_timeboxed_script_renders_resumes_stops_and_slims(trained_run, tmp_path):
    """scripts/timeboxed_train.sh: renders the scenes once (in 2 processes), seeds the run from
    START, stops at its time limit and leaves a float16 copy that continues; bad usage exits 2."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = REPO / "scripts" / "timeboxed_train.sh"
    env = {**os.environ, "PRESET": "tiny", "START": str(trained_run / "last.pt"), "COUNT": "2", "SEED": "3",
           "WORKERS": "2", "ITERS": "8", "DATA": str(tmp_path / "data"), "RUN": str(tmp_path / "run"),
           "PYTHON": sys.executable}
    for expected_step in (3, 4):  # the start is at step 2; each call makes one step within 1e-9 min
        proc = subprocess.run(["bash", str(script), str(tmp_path / "out"), "1e-9", "--device", "cpu", "--threads", "1"],
                              env=env, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert "time limit" in proc.stderr
        slim = torch.load(tmp_path / "out" / "last.fp16.pt", map_location="cpu", weights_only=False)
        assert slim["step"] == expected_step and slim["optimizer"] is None
        assert slim["run"]["total_steps"] == 8
        if expected_step == 3:
            rendered = (tmp_path / "data" / "synth.json").stat().st_mtime_ns
    assert (tmp_path / "data" / "synth.json").stat().st_mtime_ns == rendered  # not rendered again
    images = tmp_path / "data" / "training" / "image_2"
    assert sorted(p.name for p in images.iterdir()) == ["000000.png", "000001.png"]
    bad = subprocess.run(["bash", str(script), str(tmp_path / "out")], env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.strip().startswith("usage:")
