"""Parameters and FLOPs per stereo pair of each preset (eval path, the pair resized per the preset's
input policy from 1242x375, padded to the preset's multiple), counted with
``torch.utils.flop_counter.FlopCounterMode`` (multiply-add = 2 FLOPs; the RoIAlign/NMS custom ops
are not counted: no FLOP formula, and they are small next to the convolutions).

The heads are counted at their test-time worst case: the RPN's proposals are replaced by
``rpn_post_nms_top_n_test`` random boxes and the final NMS keeps ``detections_per_image`` of them
(an untrained network's proposal and detection counts are arbitrary; ResNet-101 with identity
frozen BN even overflows to no proposals at all).

Usage: ``python -m bench.model_stats [--presets tiny lite paper] [--width 1242 --height 375]
[--json OUT] [--by-module]``.
"""

from __future__ import annotations

import argparse
import json
import sys

import torch
from torch.utils.flop_counter import FlopCounterMode
from tqdm import tqdm

from model.config import get_preset, replace
from model.stereo_rcnn import build_model
from model.structures import StereoBoxes


def count(preset: str, width: int, height: int, by_module: bool = False) -> dict:
    # no score threshold and no suppression in the final NMS: detections = detections_per_image
    cfg = replace(get_preset(preset), box_score_thresh=-1.0, box_nms_iou=1.0)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    s = cfg.resize_factor(width, height)
    w, h = int(round(width * s)), int(round(height * s))
    pw = -(-w // cfg.pad_multiple) * cfg.pad_multiple
    ph = -(-h // cfg.pad_multiple) * cfg.pad_multiple
    # a random pair: proposal counts (hence head FLOPs) are those of an untrained net, i.e. the
    # test-time caps (post-NMS top-n) are usually reached
    gen = torch.Generator().manual_seed(0)
    left = torch.rand(1, 3, ph, pw, generator=gen) * 255
    right = torch.rand(1, 3, ph, pw, generator=gen) * 255
    rpn_forward = model.stereo_rpn.forward
    num_props = cfg.rpn_post_nms_top_n_test

    def fixed_proposals(feats_left, feats_right, image_size, targets=None, generator=None):
        rpn_forward(feats_left, feats_right, image_size, targets, generator)  # counted as usual
        xy = torch.rand(num_props, 2, generator=gen) * torch.tensor([pw * 0.8, ph * 0.8])
        wh = 16 + torch.rand(num_props, 2, generator=gen) * torch.tensor([pw * 0.2, ph * 0.2])
        left_boxes = torch.cat([xy, xy + wh], dim=1)
        return [StereoBoxes(left_boxes, left_boxes - torch.tensor([8.0, 0.0, 8.0, 0.0]))], {}

    model.stereo_rpn.forward = fixed_proposals
    counter = FlopCounterMode(display=False, depth=3)
    with torch.no_grad(), counter:
        outputs, _ = model(left, right)
    per_module = {k: int(sum(v.values())) for k, v in counter.get_flop_counts().items()}
    params = sum(p.numel() for p in model.parameters())
    out = {"preset": preset, "input": [pw, ph], "params": int(params), "onnx_mb_fp32": params * 4 / 2**20,
           "proposals": num_props, "detections": int(outputs[0]["scores"].shape[0]),
           "params_backbone": int(sum(p.numel() for p in model.backbone.parameters())),
           "gflops_per_pair": counter.get_total_flops() / 1e9,
           "gflops_backbone": per_module.get("StereoRCNN.backbone", 0) / 1e9,
           "gflops_rpn": per_module.get("StereoRCNN.stereo_rpn", 0) / 1e9,
           "gflops_roi_heads": per_module.get("StereoRCNN.roi_heads", 0) / 1e9}
    if by_module:
        out["by_module_gflops"] = {k: v / 1e9 for k, v in per_module.items()}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["tiny", "lite", "paper"])
    p.add_argument("--width", type=int, default=1242)
    p.add_argument("--height", type=int, default=375)
    p.add_argument("--json", default=None)
    p.add_argument("--by-module", action="store_true")
    args = p.parse_args(argv)
    rows = [count(name, args.width, args.height, args.by_module) for name in tqdm(args.presets, desc="presets")]
    for r in rows:
        print(f"{r['preset']:6s} input {r['input'][0]}x{r['input'][1]}  params {r['params'] / 1e6:7.2f} M "
              f"({r['onnx_mb_fp32']:.1f} MiB fp32)  {r['proposals']} RoIs, {r['detections']} dets  "
              f"GFLOPs/pair {r['gflops_per_pair']:8.2f} (backbone {r['gflops_backbone']:.2f}, "
              f"rpn {r['gflops_rpn']:.2f}, heads {r['gflops_roi_heads']:.2f})")
        if args.by_module:
            for k, v in r["by_module_gflops"].items():
                print(f"    {k:50s} {v:8.3f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
