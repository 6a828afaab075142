"""Plot a training run's curve from its ``log.jsonl``: losses and validation AP against iterations.

    python scripts/plot_training_curve.py RUN/log.jsonl --out curve.png [--title TEXT] [--mark STEP:LABEL ...]

``train`` lines give the total loss (the uncertainty-weighted sum, which may be negative) and the
raw head losses, smoothed over a window; ``val`` lines give AP_2d@0.7 and AP_3d@0.7 / @0.5 (R40,
moderate) of the validation subset. Where a step was logged twice (a resumed run that repeated
it) the later line wins. ``--mark`` draws a vertical line, e.g. where the training data changed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

HEAD_LOSSES = ("rpn_cls", "rpn_box", "rcnn_cls", "rcnn_box", "dimensions", "viewpoint", "keypoints")
VAL_KEYS = (("2d@0.7", "AP_2d@0.7"), ("3d@0.5", "AP_3d@0.5 (no alignment)"), ("3d@0.7", "AP_3d@0.7 (no alignment)"))


def read_log(path: Path) -> tuple[dict[int, dict], dict[int, dict]]:
    train, val = {}, {}
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        row = json.loads(line)
        kind = row.get("type")
        if kind in ("train", "val"):  # a "resume" line records changed settings, not a result
            (train if kind == "train" else val)[int(row["step"])] = row
    return train, val


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    if values.size < window or window < 2:
        return values
    kernel = np.ones(window) / window
    return np.convolve(np.pad(values, (window // 2, window - 1 - window // 2), mode="edge"), kernel, mode="valid")


def main() -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("logs", nargs="+", type=Path, help="log.jsonl files (concatenated in order)")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--title", default="training curve")
    p.add_argument("--window", type=int, default=25, help="smoothing window in logged lines")
    p.add_argument("--mark", action="append", default=[], help="STEP:LABEL vertical marker")
    args = p.parse_args()
    train, val = {}, {}
    for path in args.logs:
        t, v = read_log(path)
        train.update(t)
        val.update(v)
    steps = np.array(sorted(train))
    fig, (ax_loss, ax_ap) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for name in HEAD_LOSSES:
        vals = np.array([train[s].get(name, np.nan) for s in steps], dtype=float)
        if np.isfinite(vals).any():
            ax_loss.plot(steps, smooth(vals, args.window), label=name, lw=1.2)
    ax_loss.set_yscale("log")
    ax_loss.set_ylabel(f"head loss (mean of {args.window} logged steps)")
    ax_loss.legend(ncol=4, fontsize=8)
    ax_loss.grid(alpha=0.3)
    vsteps = np.array(sorted(val))
    for key, label in VAL_KEYS:
        ys = []
        for s in vsteps:
            try:
                ys.append(next(iter(val[s]["metrics"].values()))["R40"][key][1])
            except (KeyError, StopIteration, TypeError):
                ys.append(np.nan)
        if vsteps.size:
            ax_ap.plot(vsteps, ys, marker="o", label=label)
    ax_ap.set_ylabel("validation AP, R40 moderate")
    ax_ap.set_xlabel("iteration")
    ax_ap.set_ylim(0, 100)
    ax_ap.grid(alpha=0.3)
    ax_ap.legend(fontsize=8)
    for mark in args.mark:
        step, _, label = mark.partition(":")
        for ax in (ax_loss, ax_ap):
            ax.axvline(float(step), color="grey", ls="--", lw=1)
        ax_ap.annotate(label, (float(step), 95), fontsize=8, ha="left", color="grey")
    fig.suptitle(args.title)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}: {steps.size} train lines, {vsteps.size} validations")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
