"""DistributedDataParallel under torchrun on the CPU (gloo): two ranks share the frames and stay in
step (network and uncertainty weights), rank 0 saves, and two ranks of one pair each make the update
of one process with both pairs in its batch."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import torch

from geometry.synth.dataset import generate_dataset
from geometry.synth.settings import SynthSettings

# Run by torchrun (and once by plain python): train, then every rank saves what it ended with, so
# that the test can compare ranks (rank 0's checkpoint alone would hide a rank that drifted).
_SCRIPT = """
import sys, torch
import model.training.train as T

made, start = [], []
init = T.TrainingObjective.__init__
def record(self, *a, **k):
    init(self, *a, **k)
    made.append(self)
    start.append({k: v.detach().clone() for k, v in self.state_dict().items()})
T.TrainingObjective.__init__ = record

data, out, mode = sys.argv[1], sys.argv[2], sys.argv[3]
torch.set_num_threads(1)
if mode in ("cli", "timed"):
    from stereo_rcnn.cli import main
    timed = ["--time-limit", "1e-9"] if mode == "timed" else []
    assert main(["train", "--data", data, "--preset", "tiny", "--out", out, "--iters", "3", "--train-split", "all",
                 "--log-every", "1", "--threads", "1", "--device", "cpu", *timed]) == 0
else:  # the same global batch of 2 pairs: 2 ranks x 1 or 1 process x 2
    from model.config import get_preset, replace
    # every anchor and RoI sampled (no random subset) and SGD: the update is the batch's gradient
    cfg = replace(get_preset("tiny"), rpn_batch_per_image=10**6, box_batch_per_image=10**6, optimizer="sgd",
                  flip=False, batch_size=int(mode))
    from model.training.options import TrainOptions
    T.train(data, cfg, out, TrainOptions(iters=2, train_split="all", val_split=None, device="cpu", progress=False))
import os
rank = int(os.environ.get("RANK", "0"))  # the CLI has closed the process group by now
torch.save({"start": start[0], "end": {k: v.detach().clone() for k, v in made[0].state_dict().items()}},
           f"{out}/rank{rank}.pt")
"""


def _run(tmp_path: Path, args: list[str], ranks: int) -> None:
    script = tmp_path / "ddp_run.py"
    script.write_text(_SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if ranks > 1:
        cmd = [str(Path(sys.executable).with_name("torchrun")), "--nproc_per_node", str(ranks), "--standalone",
               str(script), *args]
    else:
        cmd = [sys.executable, str(script), *args]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]


def _dataset(root: Path, count: int) -> Path:
    generate_dataset(root, count, seed=5, val_fraction=0.5, progress=False,
                     settings=SynthSettings(image_scale=0.3, max_objects=5, z_range_m=(5.0, 25.0)))
    return root


def test_torchrun_two_ranks_stay_identical(tmp_path):
    data = _dataset(tmp_path / "synth", 4)
    out = tmp_path / "run"
    _run(tmp_path, [str(data), str(out), "cli"], ranks=2)
    lines = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    # one log (rank 0 only); each rank holds 2 of the 4 frames, so an epoch is 2 iterations
    assert [(x["step"], x["epoch"]) for x in lines] == [(1, 0), (2, 0), (3, 1)]
    ckpt = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
    assert ckpt["step"] == 3 and not any(k.startswith("module.") for k in ckpt["model"])
    r0, r1 = (torch.load(out / f"rank{r}.pt")["end"] for r in (0, 1))
    assert r0.keys() == r1.keys() and "uncertainty.log_vars" in r0
    # different frames on the two ranks, yet the same weights: gradients were all-reduced,
    # the uncertainty log-variances' included (they moved, so the comparison is not vacuous)
    assert all(torch.equal(r0[k], r1[k]) for k in r0)
    assert r0["uncertainty.log_vars"].abs().max() > 0


def test_two_ranks_make_the_update_of_one_process_with_both_pairs(tmp_path):
    # two copies of one frame: each rank's loss equals the batch's mean loss, whatever the per-image
    # normalisation, so DDP's averaged gradient must be the 2-pair batch's gradient
    data = _dataset(tmp_path / "synth", 1)
    train = data / "training"
    for sub, ext in (("image_2", "png"), ("image_3", "png"), ("calib", "txt"), ("label_2", "txt")):
        shutil.copy(train / sub / f"000000.{ext}", train / sub / f"000001.{ext}")
    _run(tmp_path, [str(data), str(tmp_path / "two"), "1"], ranks=2)
    _run(tmp_path, [str(data), str(tmp_path / "one"), "2"], ranks=1)
    two = torch.load(tmp_path / "two" / "rank0.pt")
    one = torch.load(tmp_path / "one" / "rank0.pt")
    assert all(torch.equal(one["start"][k], two["start"][k]) for k in one["start"])   # same initial weights
    update_one = torch.cat([(one["end"][k] - one["start"][k]).flatten() for k in one["start"]])
    update_two = torch.cat([(two["end"][k] - two["start"][k]).flatten() for k in one["start"]])
    assert update_one.norm() > 0
    # the same update up to float summation order (a summed instead of averaged gradient: 100 %)
    rel = float((update_two - update_one).norm() / update_one.norm())
    assert rel < 1e-3, rel


def test_a_time_limit_stops_every_rank_at_the_same_step(tmp_path):
    """Rank 0's clock decides for all: both ranks leave after step 1 (none waits for the other in
    an all-reduce), with the same weights, and rank 0 writes a resumable last.pt."""
    data = _dataset(tmp_path / "synth", 4)
    out = tmp_path / "run"
    _run(tmp_path, [str(data), str(out), "timed"], ranks=2)
    ckpt = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
    assert ckpt["step"] == 1 and ckpt["run"]["total_steps"] == 3
    r0, r1 = (torch.load(out / f"rank{r}.pt")["end"] for r in (0, 1))
    assert all(torch.equal(r0[k], r1[k]) for k in r0)
