"""bf16 against fp32 training: the same seed, data and iterations; validation loss and AP side by side.

The setting of tests/model/test_convergence.py (12 synthetic frames at half KITTI resolution, up to
24 near cars, the tiny preset at its own input scale, no flip, one torch thread), trained
``--iters`` iterations once per precision from the same initial weights and seed, validated every
``--val-every`` iterations on the training frames (``geometry.eval.kitti_eval``, AP R40). The validation
loss is the uncertainty-weighted total and the plain sum of the seven losses of every frame,
forward only in training mode, float32, with a fixed sampling generator, from each validation's
checkpoint: the same number for both runs' weights, whatever precision trained them.

    python -m bench.experiments.bench_train_parity [--iters 300] [--val-every 100] [--preset tiny] [--json OUT]
"""

from __future__ import annotations

from bench import common  # noqa: I001 - first: pins the BLAS threads before numpy loads

if __name__ == "__main__":
    common.pin_threads(common.threads_from_argv(default=1))

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402


def _val_loss(ckpt_path: Path, data: Path, cfg) -> dict:
    import torch

    from model.data.kitti import Collate, StereoKittiDataset
    from model.losses import LOSS_NAMES, UncertaintyWeighting
    from model.stereo_rcnn import build_model

    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    model = build_model(cfg)
    model.load_state_dict(ckpt["model"])
    model.train()
    unc = UncertaintyWeighting(LOSS_NAMES)
    with torch.no_grad():
        for i, name in enumerate(unc.names):
            unc.log_vars[i] = float(ckpt["uncertainty"][name])
    ds = StereoKittiDataset(data, "train", cfg, train=True, seed=0)  # targets; cfg has flip off
    collate = Collate(cfg.pad_multiple)
    gen = torch.Generator().manual_seed(123)
    totals, sums = [], []
    with torch.no_grad():
        for i in range(len(ds)):
            left, right, targets, _ = collate([ds[i]])
            _, losses = model(left, right, targets, gen)
            totals.append(float(unc(losses)[0]))
            sums.append(float(sum(losses.values())))
    return {"weighted": sum(totals) / len(totals), "sum": sum(sums) / len(sums)}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--val-every", type=int, default=100)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    import torch

    from model.config import get_preset, replace
    from geometry.synth.dataset import generate_dataset
    from geometry.synth.settings import SynthSettings
    from model.training.train import train
    from model.training.options import TrainOptions

    torch.set_num_threads(args.threads)
    result = {"machine": common.machine_record(args.threads), "iters": args.iters, "preset": args.preset,
              "runs": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = tmp / "synth"
        generate_dataset(data, 12, seed=7, val_fraction=0.0, progress=False,
                         settings=SynthSettings(image_scale=0.5, max_objects=24, z_range_m=(5.0, 24.0),
                                                x_limit_m=15.0, van_probability=0.0))
        cfg = replace(get_preset(args.preset), flip=False, warmup_iters=20)
        for precision in ("fp32", "bf16"):
            out = tmp / precision
            summary = train(data, cfg, out, TrainOptions(
                iters=args.iters, val_every=args.val_every, train_split="train", val_split="train",
                checkpoint_every=10**9, progress=True, seed=args.seed, cache_images=True, precision=precision))
            rows = []
            for line in (out / "log.jsonl").read_text().splitlines():
                rec = json.loads(line)
                if rec["type"] != "val":
                    continue
                r40 = rec["metrics"]["Car"]["R40"]
                rows.append({"step": rec["step"], "ap2d_0.7": r40["2d@0.7"], "ap3d_0.7": r40.get("3d@0.7"),
                             "val_loss": _val_loss(out / f"step_{rec['step']:07d}.pt", data, cfg)})
            result["runs"][precision] = {"it_per_s": summary["it_per_s"], "validations": rows}
    result["load_average_end"] = common.load_average()
    print(f"load average {result['machine']['load_average']} -> {result['load_average_end']}")
    for precision, run in result["runs"].items():
        for r in run["validations"]:
            print(f"  {precision} step {r['step']:5d}: val loss {r['val_loss']['weighted']:.4f} "
                  f"(sum {r['val_loss']['sum']:.4f}), AP_2d@0.7 {r['ap2d_0.7']}, AP_3d@0.7 {r['ap3d_0.7']}")
        print(f"  {precision}: {run['it_per_s']:.2f} it/s (validation included)")
    if args.json is not None:
        common.write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
