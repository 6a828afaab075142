"""Signed error of the dense alignment on synthetic car scenes, and how far their surface lies
behind the box face the alignment assumes.

    python -m bench.experiments.synth_alignment_bias [--frames 20] [--seed 7] [--surface box|front]

Per frame ``i`` of the seed (``render_frame(default_rng([seed, i]))``, as ``stereo-rcnn synth``):
the oracle's measurements of the Cars, the alignment started 3 m off (random sign), and for the
pixels of the valid region the rendered depth (the renderer's buffer) minus the depth at which the
pixel's ray enters the true box. Prints, per range bucket, the median signed and absolute error and
the median over cars of the per-car median recess.
"""

from __future__ import annotations

import argparse

import numpy as np

from geometry.pipeline.alignment import AlignmentOptions, align_boxes, ray_box_depth, valid_region_pixels
from geometry.eval.oracle import BUCKETS_M, oracle_measurements
from geometry.synth.render import render_frame
from geometry.synth.settings import SynthSettings


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--surface", choices=("box", "front"), default="box")
    args = ap.parse_args()
    settings = SynthSettings()
    opts = AlignmentOptions(surface=args.surface)
    z_all, dz_all, recess_all = [], [], []
    for i in range(args.frames):
        frame = render_frame(np.random.default_rng([args.seed, i]), settings)
        size = (frame.left.shape[1], frame.left.shape[0])
        dets, truth = oracle_measurements(frame.labels, frame.stereo, size, np.random.default_rng(i), 0.0)
        if len(dets) == 0:
            continue
        loc, hwl, ry = truth["location"], truth["dimensions"], truth["rotation_y"]
        sign = np.where(np.random.default_rng([1, i]).random(len(dets)) < 0.5, -1.0, 1.0)
        res = align_boxes(frame.left, frame.right, frame.stereo, loc, hwl, ry, dets.boxes_left, dets.boundary_u,
                          z_start_m=loc[:, 2] + 3.0 * sign, options=opts)
        uv, mask = valid_region_pixels(dets.boxes_left, dets.boundary_u, size, opts.max_pixels)
        depth, hit = ray_box_depth(uv, mask, frame.stereo, loc, hwl, ry, opts.edge_margin_px, opts.min_incidence_cos)
        seen = frame.left_buffers.xyz_in_rect[uv[..., 1].astype(int), uv[..., 0].astype(int), 2]
        recess = np.where(hit, seen - depth, np.nan)
        ok = res.aligned & hit.any(axis=1)
        z_all.append(loc[ok, 2])
        dz_all.append(res.depth_m[ok] - loc[ok, 2])
        recess_all.append(np.nanmedian(recess[ok], axis=1))
    z, dz, rec = np.concatenate(z_all), np.concatenate(dz_all), np.concatenate(recess_all)
    print(f"{args.frames} frames, seed {args.seed}, surface {args.surface}: {z.size} cars")
    for lo, hi in BUCKETS_M:
        b = (z >= lo) & (z < hi)
        if b.any():
            print(f"{lo:4.0f}-{hi:2.0f} m  n {b.sum():3d}  signed dz median {np.median(dz[b]):+.3f} m  "
                  f"|dz| median {np.median(np.abs(dz[b])):.3f} m  too deep {np.mean(dz[b] > 0):.2f}  "
                  f"recess median {np.median(rec[b]):.3f} m")


if __name__ == "__main__":
    main()
