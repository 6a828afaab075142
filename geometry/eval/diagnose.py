"""Which network output limits the 3D boxes: ground-truth substitution, one output group at a time.

For every frame, the network's detections are matched to the Car labels (greedy by score, left-box
IoU >= ``MATCH_IOU``). For each *variant* the matched detections get one group of their outputs
replaced by the value a perfect network would give (:func:`geometry.eval.oracle.truth_measurements`;
with a model's box silhouette the boxes are given in the network's label-box form, which the
pipeline maps back to exactly the projected 3D boxes),
then the same geometry (estimator, dense alignment, rectify, and the width/length refit except
where the dimensions are the substituted ones) runs and the frame's KITTI result
objects are scored as usual. Unmatched detections (false positives) are kept unchanged in every
variant, so the AP differences isolate what each group costs on the cars that were found.

Variants (``VARIANTS``):

- ``network``: the network alone (no substitution);
- ``boxes``: left and right 2D boxes, the projected 3D boxes (mapped to label-box form by the
  model's silhouette; a ``box_target="both"`` model's ``projected_boxes_*`` outputs are replaced by
  them unmapped): what the geometry models, so this row is the geometry's ceiling for boxes;
- ``label_boxes``: left and right 2D boxes as the annotation gives them (the label box, and
  :func:`geometry.pipeline.silhouette.label_right_box`): what a perfect box head trained on label boxes
  (config ``box_target="label"``) would give. The gap between the two rows is the box model's
  error (a car's label box is not its projected box shrunk by the mean silhouette), which no box
  head trained on label boxes can close; a head trained on projected boxes
  (``box_target="projected"`` or ``"both"``) has the ``boxes`` row as its ceiling;
- ``keypoints``: the perspective keypoint (u and corner) and the two boundary keypoints;
- ``dimensions``: h w l;
- ``viewpoint``: alpha;
- ``all``: every group above (what the geometry does with perfect measurements);
- ``width``, ``length``: the one dimension alone (which of the two a network that has learnt
  neither loses more by; the other dimension and h stay the network's, and the width/length refit
  is off as in ``dimensions``).

Per variant: AP_3d at IoU 0.7 and 0.5 (R40, easy/moderate/hard) and the mean 3D IoU of the matched
detections with their labels (an object the geometry rejects counts as IoU 0).

Beside the variants, how wrong each output group of the matched detections is (:func:`output_errors`):
per dimension the median absolute error, that of a constant (the mean of the matched labels: what a
head that learnt nothing would reach) and the correlation with the truth; the viewpoint's median
absolute error and its shares within 0.2 rad and off by more than pi/2 (facing the other way); the
median absolute error of each edge of the boxes the geometry gets (the network's projected boxes, or
its boxes widened by the silhouette) against the projected 3D boxes, in pixels; the share of keypoints on the right corner and
their median u error. A head whose error is no better than the constant's is where training
should look first.

And why the network variant's wrong boxes are wrong (:func:`wrong_box_causes`): of the matched
detections whose final 3D box overlaps its car with IoU below 0.5 (and below 0.7), the share that
one replacement of the final box's own numbers by the label's would make right (position x and z,
depth z alone, yaw, the three dimensions, length alone), and how many of them, and of the right
ones, are occluded cars.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from geometry.pipeline.alignment import AlignmentOptions
from geometry.boxes3d import corners_from_boxes, wrap_angle
from geometry.calib import RectifiedStereo
from geometry.detections import Detections
from geometry.pipeline.dimension_fit import DimensionFitOptions
from geometry.iou3d import greedy_match, iou2d_matrix, iou3d_pairs
from geometry.eval.kitti_eval import evaluate
from geometry.kitti.labels import KittiObject, labels_to_arrays
from geometry.eval.oracle import truth_measurements
from geometry.pipeline.objects3d import estimate_objects, geometry_boxes
from geometry.kitti.records import kitti_objects
from geometry.pipeline.silhouette import label_right_box, to_label_boxes

MATCH_IOU = 0.5
# variant -> Detections fields taken from the ground truth ("label_boxes": from the labels' own
# boxes, the targets of a label-box head, instead of the projected 3D boxes; their projected boxes
# are NaN, so the geometry widens them by the silhouette as it would a label-box head's)
_BOXES = ("boxes_left", "boxes_right", "projected_boxes_left", "projected_boxes_right")
VARIANTS: dict[str, tuple[str, ...]] = {
    "network": (),
    "boxes": _BOXES,
    "label_boxes": _BOXES,
    "keypoints": ("keypoint_u", "keypoint_corner", "boundary_u"),
    "dimensions": ("dimensions",),
    "viewpoint": ("alpha",),
}
VARIANTS["all"] = tuple(dict.fromkeys(f for fields in VARIANTS.values() for f in fields))
# one column of ``dimensions`` (h w l): a pseudo-field that :func:`substitute` understands
DIMENSION_COLUMNS = {"dimension_w": 1, "dimension_l": 2}
VARIANTS["width"] = ("dimension_w",)
VARIANTS["length"] = ("dimension_l",)
# box-7 columns (x y z h w l ry) that :func:`wrong_box_causes` takes from the label, per cause
CAUSES: dict[str, tuple[int, ...]] = {"position": (0, 2), "depth": (2,), "yaw": (6,), "dimensions": (3, 4, 5),
                                      "length": (5,)}
WRONG_BELOW = (0.5, 0.7)


def match_to_labels(boxes: np.ndarray, scores: np.ndarray, gt_boxes: np.ndarray,
                    min_iou: float = MATCH_IOU) -> np.ndarray:
    """(N,) index of the label each detection is matched to, -1 for none.

    boxes: (N, 4) detections' left boxes; scores: (N,); gt_boxes: (M, 4). Greedy in descending
    score: each detection takes the free label of highest IoU if that IoU >= ``min_iou``.
    """
    if boxes.shape[0] == 0 or gt_boxes.shape[0] == 0:
        return np.full(boxes.shape[0], -1, dtype=np.int64)
    iou = iou2d_matrix(np.asarray(boxes, np.float64), np.asarray(gt_boxes, np.float64))
    return greedy_match(iou, scores, min_iou)


def substitute(dets: Detections, truth: Detections, match: np.ndarray, names: tuple[str, ...]) -> Detections:
    """``dets`` with the fields ``names`` of each matched row (``match >= 0``) taken from ``truth``
    (``truth`` row ``match[i]``); a name of :data:`DIMENSION_COLUMNS` takes that column of
    ``dimensions`` only."""
    if not names or not np.any(match >= 0):
        return dets
    rows = np.flatnonzero(match >= 0)
    changes = {}
    for name in names:
        if name in DIMENSION_COLUMNS:
            values = changes.get("dimensions", np.array(dets.dimensions, copy=True))
            column = DIMENSION_COLUMNS[name]
            values[rows, column] = truth.dimensions[match[rows], column]
            changes["dimensions"] = values
        else:
            values = np.array(getattr(dets, name), copy=True)
            values[rows] = getattr(truth, name)[match[rows]]
            changes[name] = values
    return replace(dets, **changes)


def _substitutes_dimensions(names: tuple[str, ...]) -> bool:
    return any(n == "dimensions" or n in DIMENSION_COLUMNS for n in names)


def label_box_truth(arr: dict[str, np.ndarray], cars: np.ndarray, stereo: RectifiedStereo,
                    image_size: tuple[int, int], truth: Detections) -> Detections:
    """``truth`` with the boxes the network is trained on: each Car's label box, and its right
    box by :func:`label_right_box` (the edges moved by the extreme corners' disparities)."""
    bbox = arr["bbox"][cars].astype(np.float64)
    corners = corners_from_boxes(arr["location"][cars], arr["dimensions"][cars], arr["rotation_y"][cars])
    u_left, u_right = stereo.project_left(corners)[..., 0], stereo.project_right(corners)[..., 0]
    nan = np.full_like(bbox, np.nan)
    return replace(truth, boxes_left=bbox, boxes_right=label_right_box(bbox, u_left, u_right, image_size[0]),
                   projected_boxes_left=nan, projected_boxes_right=nan)


@dataclass
class DiagnoseAccumulator:
    """Collects per-frame results of every variant; :meth:`summary` scores them."""

    class_names: tuple[str, ...]
    alignment_options: AlignmentOptions = AlignmentOptions()
    align: bool = True
    silhouette: np.ndarray | None = None  # the model's (C, 4) box silhouette (geometry/pipeline/silhouette.py)
    gt_frames: list[list[KittiObject]] = field(default_factory=list)
    pred_frames: dict[str, list[list[KittiObject]]] = field(default_factory=lambda: {v: [] for v in VARIANTS})
    iou3d: dict[str, list[np.ndarray]] = field(default_factory=lambda: {v: [] for v in VARIANTS})
    detections: int = 0
    matched: int = 0
    pairs: list[tuple[Detections, Detections]] = field(default_factory=list)  # (network, truth), matched rows
    # the network variant's matched boxes: (final box (K, 7), label box (K, 7), label occluded (K,))
    final_boxes: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)

    def add_frame(self, dets: Detections, labels: list[KittiObject], stereo: RectifiedStereo,
                  left_rgb: np.ndarray, right_rgb: np.ndarray) -> None:
        """One frame: ``dets`` in the images' pixels, ``labels`` all its label objects."""
        image_size = (int(left_rgb.shape[1]), int(left_rgb.shape[0]))
        arr = labels_to_arrays(labels)
        cars = np.flatnonzero(arr["type"] == "Car") if len(labels) else np.zeros(0, dtype=np.int64)
        is_car = np.array([self.class_names[int(lab) - 1] == "Car" for lab in dets.labels], dtype=bool)
        match = np.full(len(dets), -1, dtype=np.int64)
        if cars.size and is_car.any():
            sub = match_to_labels(dets.boxes_left[is_car], dets.scores[is_car], arr["bbox"][cars])
            match[np.flatnonzero(is_car)] = sub
        truth = truth_measurements(arr, cars, stereo, image_size) if cars.size else None
        if truth is not None:
            # what a second box regressor (box_target="both") would give: the projections themselves
            truth = replace(truth, projected_boxes_left=truth.boxes_left, projected_boxes_right=truth.boxes_right)
        if truth is not None and self.silhouette is not None:
            # the network's boxes are label-style: the pipeline maps them back with the silhouette,
            # so the substituted boxes give the geometry exactly the projected 3D boxes
            truth = replace(truth, boxes_left=to_label_boxes(truth.boxes_left, truth.labels, self.silhouette),
                            boxes_right=to_label_boxes(truth.boxes_right, truth.labels, self.silhouette))
        label_truth = label_box_truth(arr, cars, stereo, image_size, truth) if truth is not None else None
        gt_box7 = (np.concatenate([arr["location"], arr["dimensions"], arr["rotation_y"][:, None]], axis=1)[cars]
                   if cars.size else np.zeros((0, 7)))
        self.gt_frames.append(list(labels))
        self.detections += len(dets)
        self.matched += int(np.sum(match >= 0))
        if truth is not None and np.any(match >= 0):
            rows = np.flatnonzero(match >= 0)
            self.pairs.append((dets[rows], truth[match[rows]]))
        for variant, names in VARIANTS.items():
            source = label_truth if variant == "label_boxes" else truth
            d = substitute(dets, source, match, names) if truth is not None else dets
            # substituted dimensions are the truth: the width/length refit (stage 3b) would only
            # pull them towards what the network's boxes say
            fit = DimensionFitOptions(enabled=not _substitutes_dimensions(names))
            objs = estimate_objects(d, stereo, left_rgb, right_rgb, align=self.align, image_size=image_size,
                                    alignment_options=self.alignment_options, silhouette=self.silhouette,
                                    dimension_fit=fit)
            self.pred_frames[variant].append(kitti_objects(d, objs, self.class_names))
            rows = np.flatnonzero(match >= 0)
            iou = np.zeros(rows.size)
            if rows.size:
                pred = np.concatenate([objs.location, objs.dimensions, objs.rotation_y[:, None]], axis=1)[rows]
                ok = objs.valid[rows] & np.all(np.isfinite(pred), axis=1)
                if ok.any():
                    iou[ok] = iou3d_pairs(pred[ok], gt_box7[match[rows][ok]])
                    if variant == "network":
                        g = match[rows][ok]
                        self.final_boxes.append((pred[ok], gt_box7[g], arr["occluded"][cars][g]))
            self.iou3d[variant].append(iou)

    def summary(self) -> dict:
        """``{"frames", "detections", "matched", "variants": {name: {"ap3d_0.7_r40": [e, m, h],
        "ap3d_0.5_r40": [...], "ap_bev_0.5_r40": [...], "mean_iou3d_matched": x}}}``."""
        out = {"frames": len(self.gt_frames), "detections": self.detections, "matched": self.matched,
               "match_iou": MATCH_IOU, "align": self.align, "variants": {}}
        for variant in VARIANTS:
            res = evaluate(self.gt_frames, self.pred_frames[variant], classes=("Car",))["Car"]["R40"]
            ious = np.concatenate(self.iou3d[variant]) if self.iou3d[variant] else np.zeros(0)
            out["variants"][variant] = {
                "ap3d_0.7_r40": res["3d@0.7"], "ap3d_0.5_r40": res["3d@0.5"], "ap_bev_0.5_r40": res["bev@0.5"],
                "mean_iou3d_matched": float(ious.mean()) if ious.size else None}
        out["outputs"] = output_errors(*(Detections.concatenate([p[i] for p in self.pairs]) for i in (0, 1)),
                                       silhouette=self.silhouette)
        if self.final_boxes:
            pred, gt, occluded = (np.concatenate(column) for column in zip(*self.final_boxes))
        else:
            pred, gt, occluded = np.zeros((0, 7)), np.zeros((0, 7)), np.zeros(0)
        out["wrong_boxes"] = wrong_box_causes(pred, gt, occluded)
        return out


def wrong_box_causes(pred: np.ndarray, gt: np.ndarray, occluded: np.ndarray) -> dict:
    """Why final 3D boxes ``pred`` (K, 7: x y z h w l ry) miss their labels ``gt`` (K, 7): per
    threshold of :data:`WRONG_BELOW`, the wrong boxes (IoU below it), the share of them that each
    :data:`CAUSES` replacement makes right, and the share of occluded cars (``occluded`` (K,) KITTI
    occlusion level > 0) among the wrong and among the right boxes."""
    pred, gt = np.asarray(pred, np.float64).reshape(-1, 7), np.asarray(gt, np.float64).reshape(-1, 7)
    hidden = np.asarray(occluded).reshape(-1) > 0
    iou = iou3d_pairs(pred, gt) if len(pred) else np.zeros(0)
    out = {}
    for below in WRONG_BELOW:
        wrong = iou < below
        causes = {}
        for cause, columns in CAUSES.items():
            fixed = pred[wrong].copy()
            fixed[:, columns] = gt[wrong][:, columns]
            causes[cause] = float(np.mean(iou3d_pairs(fixed, gt[wrong]) >= below)) if wrong.any() else None
        out[str(below)] = {"boxes": int(len(iou)), "wrong": int(wrong.sum()), "made_right_by": causes,
                           "occluded_wrong": float(hidden[wrong].mean()) if wrong.any() else None,
                           "occluded_right": float(hidden[~wrong].mean()) if (~wrong).any() else None}
    return out


def _median(x: np.ndarray) -> float | None:
    return float(np.median(x)) if x.size else None


def _correlation(a: np.ndarray, b: np.ndarray) -> float | None:
    if a.size < 3 or np.std(a) == 0 or np.std(b) == 0:
        return None
    return float(np.corrcoef(a, b)[0, 1])


BOX_EDGES = (("left x1", "boxes_left", 0), ("left y1", "boxes_left", 1), ("left x2", "boxes_left", 2),
             ("left y2", "boxes_left", 3), ("right x1", "boxes_right", 0), ("right x2", "boxes_right", 2))


def output_errors(net: Detections, truth: Detections, silhouette: np.ndarray | None = None) -> dict:
    """How far the network's outputs ``net`` are from ``truth`` (the same rows: matched detections).
    Box edges compare the boxes the geometry gets (:func:`geometry.pipeline.objects3d.geometry_boxes`: a
    model's own projected boxes, else its boxes widened by ``silhouette``) with the truth's
    projected boxes.

    Returns ``{"matched": n, "dimensions": {"h"|"w"|"l": {"median_abs_error_m", "constant_median_abs_error_m",
    "correlation"}}, "viewpoint": {"median_abs_error_rad", "within_0.2_rad", "flipped"},
    "box_edges_median_abs_error_px": {edge: px}, "keypoints": {"labelled", "corner_right",
    "median_abs_u_error_px"}}``; a statistic without enough rows is None.
    """
    n = len(net)
    dims = {}
    for j, name in enumerate("hwl"):
        p, t = np.asarray(net.dimensions[:, j], np.float64), np.asarray(truth.dimensions[:, j], np.float64)
        dims[name] = {"median_abs_error_m": _median(np.abs(p - t)),
                      "constant_median_abs_error_m": _median(np.abs(t - t.mean())) if n else None,
                      "correlation": _correlation(p, t)}
    alpha_err = np.abs(wrap_angle(np.asarray(net.alpha, np.float64) - truth.alpha))
    viewpoint = {"median_abs_error_rad": _median(alpha_err),
                 "within_0.2_rad": float(np.mean(alpha_err < 0.2)) if n else None,
                 "flipped": float(np.mean(alpha_err > np.pi / 2)) if n else None}
    net_boxes = dict(zip(("boxes_left", "boxes_right"), geometry_boxes(net, silhouette)))
    truth_boxes = dict(zip(("boxes_left", "boxes_right"), geometry_boxes(truth, None)))
    edges = {name: _median(np.abs(net_boxes[field][:, k] - truth_boxes[field][:, k])) for name, field, k in BOX_EDGES}
    labelled = (truth.keypoint_corner >= 0) & (truth.keypoint_corner <= 3)
    right = labelled & (net.keypoint_corner == truth.keypoint_corner)
    keypoints = {"labelled": int(labelled.sum()),
                 "corner_right": float(right.sum() / labelled.sum()) if labelled.any() else None,
                 "median_abs_u_error_px": _median(np.abs(net.keypoint_u[right] - truth.keypoint_u[right]))}
    return {"matched": n, "dimensions": dims, "viewpoint": viewpoint, "box_edges_median_abs_error_px": edges,
            "keypoints": keypoints}


def format_summary(summary: dict) -> str:
    """A Markdown table: one row per variant (moderate AP values, mean IoU)."""
    lines = [f"{summary['frames']} frames, {summary['detections']} detections, {summary['matched']} matched "
             f"to a Car label (left-box IoU >= {summary['match_iou']}); R40, easy / moderate / hard",
             "", "| ground truth for | AP_3d@0.7 | AP_3d@0.5 | AP_bev@0.5 | mean 3D IoU (matched) |",
             "|---|---|---|---|---|"]

    def trio(v):
        return " / ".join("-" if x is None else f"{x:.1f}" for x in v)

    for name, row in summary["variants"].items():
        label = {"network": "nothing (network alone)", "all": "all groups", "boxes": "boxes (projected 3D boxes)",
                 "label_boxes": "boxes (label boxes)", "width": "width alone (refit off)",
                 "length": "length alone (refit off)"}.get(name, name)
        iou = "-" if row["mean_iou3d_matched"] is None else f"{row['mean_iou3d_matched']:.3f}"
        lines.append(f"| {label} | {trio(row['ap3d_0.7_r40'])} | {trio(row['ap3d_0.5_r40'])} | "
                     f"{trio(row['ap_bev_0.5_r40'])} | {iou} |")
    if "outputs" in summary:
        lines += ["", *format_output_errors(summary["outputs"])]
    if "wrong_boxes" in summary:
        lines += ["", *format_wrong_boxes(summary["wrong_boxes"])]
    return "\n".join(lines) + "\n"


def format_output_errors(errors: dict) -> list[str]:
    """Markdown lines: the :func:`output_errors` of the matched detections."""
    def num(x, fmt):
        return "-" if x is None else format(x, fmt)

    lines = [f"Network outputs of the {errors['matched']} matched detections against the truth:", "",
             "| output | median abs error | constant (label mean) | correlation with truth |", "|---|---|---|---|"]
    for name, row in errors["dimensions"].items():
        lines.append(f"| dimension {name} | {num(row['median_abs_error_m'], '.3f')} m | "
                     f"{num(row['constant_median_abs_error_m'], '.3f')} m | {num(row['correlation'], '.2f')} |")
    vp = errors["viewpoint"]
    lines.append(f"| viewpoint alpha | {num(vp['median_abs_error_rad'], '.3f')} rad | - | "
                 f"within 0.2 rad {num(vp['within_0.2_rad'], '.0%')}, "
                 f"facing the other way {num(vp['flipped'], '.0%')} |")
    for name, px in errors["box_edges_median_abs_error_px"].items():
        lines.append(f"| box edge {name} | {num(px, '.2f')} px | - | - |")
    kp = errors["keypoints"]
    lines.append(f"| keypoint u (right corner: {num(kp['corner_right'], '.0%')} of {kp['labelled']}) | "
                 f"{num(kp['median_abs_u_error_px'], '.2f')} px | - | - |")
    return lines


def format_wrong_boxes(causes: dict) -> list[str]:
    """Markdown lines: the :func:`wrong_box_causes` of the network's matched boxes."""
    def share(x):
        return "-" if x is None else f"{x:.0%}"

    rows = list(causes.items())
    lines = ["Why the matched boxes are wrong: the share of them one replacement by the label's value makes right", "",
             "| | " + " | ".join(f"IoU < {below}" for below, _ in rows) + " |", "|---" * (len(rows) + 1) + "|",
             "| wrong boxes | " + " | ".join(f"{r['wrong']} of {r['boxes']}" for _, r in rows) + " |"]
    for cause in CAUSES:
        lines.append(f"| {cause} | " + " | ".join(share(r["made_right_by"][cause]) for _, r in rows) + " |")
    lines.append("| occluded cars: wrong / right | "
                 + " | ".join(f"{share(r['occluded_wrong'])} / {share(r['occluded_right'])}" for _, r in rows) + " |")
    return lines
