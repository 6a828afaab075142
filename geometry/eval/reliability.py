"""How far ``score_3d`` and ``depth_interval_m`` can be trusted, measured on a ``predict`` folder.

``score_3d`` promises P(3D IoU >= the confidence's target IoU). Over every predicted box of the
frames, :func:`reliability` sorts the boxes by ``score_3d`` into equal-count bins and compares each
bin's mean score with its share of boxes that reach the target IoU: the expected calibration error
(ECE) is the count-weighted mean gap; the AUROC says how well the score ranks right above wrong (a
constant score is calibrated and useless, so both are reported). The depth intervals are checked on
the boxes matched to a labelled car with some 3D overlap (those they are fitted on): the share
whose car's depth lies inside, per distance bucket of the estimated depth (:func:`geometry.eval.depth_interval_fit.coverage_by_bucket`).

Matching is the confidence fit's (:func:`geometry.eval.confidence_fit.matched_labels`: greedy by
detection score, left-box IoU >= 0.5, among labels of the box's class).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geometry.errors import KittiFormatError
from geometry.eval.confidence_fit import auc, match_boxes
from geometry.eval.depth_interval_fit import coverage_by_bucket
from geometry.eval.kitti_eval import read_prediction_records
from geometry.kitti.dataset import DatasetError, KittiFolder

BINS = 10


def _box7(records: list[dict]) -> np.ndarray:
    return np.array([[*r["location"], r["dimensions"]["height"], r["dimensions"]["width"],
                      r["dimensions"]["length"], r["rotation_y"]] for r in records], np.float64).reshape(-1, 7)


def matched_boxes(gt_root: str | Path, pred_dir: str | Path, split: str | Path | None = None) -> dict[str, np.ndarray]:
    """Every predicted box of the split's frames (the JSON records of ``predict``), with the 3D IoU
    and depth of the label it matches (0 and NaN for none): arrays ``score_3d``, ``iou``, ``z``,
    ``z_true``, ``interval`` (N, 2; NaN where a box has none)."""
    folder = KittiFolder(gt_root)
    if not folder.has_labels():
        raise DatasetError(f"{gt_root}: no training/label_2 folder (ground truth needed)")
    pred_dir = Path(pred_dir)
    cols: dict[str, list] = {"score_3d": [], "iou": [], "z": [], "z_true": [], "interval": []}
    for fid in folder.split_ids(split):
        path = pred_dir / f"{fid}.json"
        if not path.is_file():
            raise DatasetError(f"{path}: missing (the reliability needs predict's JSON records)")
        records = [r for r in read_prediction_records(path) if r.get("location") is not None]
        if not records:
            continue
        if any(r.get("score_3d") is None for r in records):
            raise KittiFormatError(str(path), None, "records without score_3d (a model without a fitted confidence?)")
        boxes = _box7(records)
        iou, z_true = match_boxes(np.array([r["class"] for r in records]),
                                  np.array([r["box_left"] for r in records], np.float64),
                                  np.array([r["score"] for r in records], np.float64),
                                  boxes, np.ones(len(records), bool), folder.labels(fid))
        cols["score_3d"].append([r["score_3d"] for r in records])
        cols["iou"].append(iou)
        cols["z"].append(boxes[:, 2])
        cols["z_true"].append(z_true)
        cols["interval"].append([r.get("depth_interval_m") or [np.nan, np.nan] for r in records])
    if not cols["iou"]:
        raise DatasetError(f"{pred_dir}: no predicted 3D boxes in the split's frames")
    out = {k: np.concatenate([np.asarray(v, np.float64) for v in vals]) for k, vals in cols.items() if k != "interval"}
    out["interval"] = np.concatenate([np.asarray(v, np.float64).reshape(-1, 2) for v in cols["interval"]])
    return out


def reliability(score: np.ndarray, right: np.ndarray, bins: int = BINS) -> dict:
    """Equal-count bins of ``score`` (N,) against the outcome ``right`` (N,) bool: per bin the count,
    mean score and share right; the ECE and the AUROC."""
    score, right = np.asarray(score, np.float64), np.asarray(right, bool)
    order = np.argsort(score, kind="stable")
    rows = []
    for part in np.array_split(order, min(bins, score.size)):
        rows.append({"boxes": int(part.size), "mean_score": float(score[part].mean()),
                     "share_right": float(right[part].mean())})
    ece = sum(r["boxes"] * abs(r["mean_score"] - r["share_right"]) for r in rows) / max(score.size, 1)
    return {"boxes": int(score.size), "right": int(right.sum()), "ece": float(ece), "auroc": auc(score, right),
            "bins": rows}


def trust_report(gt_root: str | Path, pred_dir: str | Path, split: str | Path | None = None,
                 target_iou: float = 0.7) -> dict:
    """:func:`reliability` of ``score_3d`` at ``target_iou`` over every box, and the depth intervals'
    coverage per bucket over the matched boxes that carry one."""
    m = matched_boxes(gt_root, pred_dir, split)
    report = {"target_iou": target_iou, **reliability(m["score_3d"], m["iou"] >= target_iou)}
    # the boxes the intervals are fitted on: matched to a car with some 3D overlap
    has = (m["iou"] > 0) & np.isfinite(m["z_true"]) & np.all(np.isfinite(m["interval"]), axis=1)
    report["depth_interval"] = coverage_by_bucket(m["interval"][has], m["z_true"][has], m["z"][has])
    return report


def format_trust_report(report: dict) -> str:
    lines = [f"score_3d: {report['boxes']} boxes, {report['right']} with 3D IoU >= {report['target_iou']}; "
             f"ECE {report['ece']:.3f} ({len(report['bins'])} equal-count bins), AUROC {report['auroc']:.3f}",
             "  bin  boxes  mean score_3d  share right"]
    lines += [f"  {i:>3}  {b['boxes']:>5}  {b['mean_score']:>13.3f}  {b['share_right']:>11.3f}"
              for i, b in enumerate(report["bins"], 1)]
    lines.append("depth_interval_m (matched boxes, by estimated depth): bucket, boxes, coverage, median width")
    for b in report["depth_interval"]:
        cov = "-" if b["coverage"] is None else f"{b['coverage']:.1%}"
        width = "-" if b["median_width_m"] is None else f"{b['median_width_m']:.2f} m"
        lines.append(f"  {b['bucket']:>8}  {b['boxes']:>5}  {cov:>6}  {width}")
    return "\n".join(lines) + "\n"


def plot_trust_report(report: dict, path: str | Path) -> None:
    """The reliability diagram (left) and the depth-interval coverage per bucket (right), as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4.2), gridspec_kw={"width_ratios": [1.2, 1]})
    conf = [b["mean_score"] for b in report["bins"]]
    acc = [b["share_right"] for b in report["bins"]]
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="perfectly calibrated")
    ax.plot(conf, acc, "o-", color="tab:blue", label=f"score_3d (ECE {report['ece']:.3f}, AUROC {report['auroc']:.3f})")
    ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="mean score_3d of the bin",
           ylabel=f"share with 3D IoU >= {report['target_iou']}",
           title=f"reliability, {report['boxes']} boxes in {len(conf)} equal-count bins")
    ax.legend(loc="upper left", fontsize=8)
    buckets = [b for b in report["depth_interval"] if b["coverage"] is not None]
    xs = np.arange(len(buckets))
    bx.bar(xs, [100 * b["coverage"] for b in buckets], color="tab:green")
    bx.axhspan(85, 95, color="0.85", zorder=0, label="85-95 %")
    for x, b in zip(xs, buckets):
        bx.text(x, 100 * b["coverage"] + 1, f"{b['coverage']:.0%}\n±{b['median_width_m'] / 2:.1f} m", ha="center", fontsize=8)
    bx.set(xticks=xs, xticklabels=[f"{b['bucket']}\n({b['boxes']})" for b in buckets], ylim=(0, 110),
           ylabel="true depth inside depth_interval_m (%)", title="90 % depth intervals")
    bx.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
