"""``stereo-rcnn predict``: the same pipeline with a PyTorch checkpoint or an exported ONNX model.

``--checkpoint`` runs the network in torch (``model.predict``); ``--model`` runs it in
onnxruntime exactly as the service does (``service.batch.predict``). Both write the same files
(:func:`geometry.kitti.predictions.write_prediction`). ``--model ... --ray`` spreads the frames over
a Ray cluster (``service.batch.ray_predict``, extra ``ray``), again with the same files.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from geometry.kitti.predictions import prediction_manifest, start_prediction_folder
from geometry.kitti.records import DEFAULT_KITTI_SCORE, KITTI_SCORES
from service.inference.backends import BACKENDS, DEFAULT_BACKEND


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="a checkpoint written by `stereo-rcnn train` (needs torch)")
    src.add_argument("--model", help="an ONNX model written by `stereo-rcnn export`")
    p.add_argument("--data", required=True, help="KITTI-layout folder (training/image_2, image_3, calib)")
    p.add_argument("--subset", choices=("training", "testing"), default="training",
                   help="the folder under --data to read (testing: KITTI's benchmark images, no labels)")
    p.add_argument("--split", default=None,
                   help="ImageSets name (val, train), a path to a list file, or 'all' "
                        "(default: val for --subset training, every frame for --subset testing)")
    p.add_argument("--out", required=True, help="output folder for NNNNNN.txt and NNNNNN.json")
    p.add_argument("--no-align", action="store_true", help="skip dense alignment")
    p.add_argument("--test-time-flip", action="store_true",
                   help="with --model: run the network on the flipped pair too and average the boxes "
                        "(a second network pass per frame; docs/GEOMETRY.md 1d)")
    p.add_argument("--score-threshold", type=float, default=None, help="drop detections below this score")
    p.add_argument("--kitti-score", choices=KITTI_SCORES, default=None,
                   help="the score of the KITTI lines: the 3D confidence of a model fitted with `stereo-rcnn "
                        "fit-confidence` (docs/GEOMETRY.md 1e; the default with --model, the detection score for "
                        "a model without one) or the detection score (the default with --checkpoint)")
    p.add_argument("--backend", default=None, choices=BACKENDS,
                   help=f"with --model: inference backend (default {DEFAULT_BACKEND}; docs/SERVICE.md)")
    p.add_argument("--limit", type=int, default=None, help="only the first N frames of the split")
    p.add_argument("--threads", type=int, default=None,
                   help="onnxruntime intra-op threads of a --model session (default 2; with --ray 1 per actor)")
    p.add_argument("--ray", action="store_true", help="with --model: spread the frames over a Ray cluster")
    p.add_argument("--address", help="with --ray: join this Ray cluster instead of starting a local one")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run in --out: keep its finished frames (refused when the model "
                        "or the flags differ from its predict.json)")


def run(args: argparse.Namespace) -> int:
    if args.checkpoint and args.backend:
        raise ValueError("--backend applies to --model (an ONNX graph), not to --checkpoint")
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    if args.kitti_score == "3d" and not args.model:
        raise ValueError("--kitti-score 3d needs the 3D confidence of an exported model: use --model MODEL.onnx")
    if args.kitti_score is None:  # the default where there can be a 3D confidence: an exported model
        args.kitti_score = DEFAULT_KITTI_SCORE if args.model else "detection"
    if args.test_time_flip and not args.model:
        raise ValueError("--test-time-flip runs an exported model: use --model MODEL.onnx")
    if args.ray and not args.model:
        raise ValueError("--ray runs an exported model: use --model MODEL.onnx (stereo-rcnn export)")
    if args.address and not args.ray:
        raise ValueError("--address needs --ray")
    if args.split is None:
        args.split = "val" if args.subset == "training" else "all"
    options = {"subset": args.subset, "split": args.split, "limit": args.limit, "align": not args.no_align,
                 "score_threshold": args.score_threshold, "kitti_score": args.kitti_score}
    model_file = Path(args.checkpoint or args.model)
    if not model_file.is_file():
        raise FileNotFoundError(f"no such file: {model_file}")
    # what the files depend on (not --threads, --ray, --address: they change the speed, not the results)
    manifest = prediction_manifest(model_file, {**options, "data": str(Path(args.data).resolve()),
                                                "backend": args.backend, "test_time_flip": args.test_time_flip})
    done = start_prediction_folder(args.out, manifest, args.resume)
    if args.checkpoint:
        from model.predict import predict_checkpoint

        summary = predict_checkpoint(args.checkpoint, args.data, args.out, **options, skip=done)
    else:
        onnx = {"backend": args.backend, "threads": args.threads, "test_time_flip": args.test_time_flip}
        if args.ray:
            from service.batch.ray_predict import predict_folder_on_ray

            summary = predict_folder_on_ray(args.model, args.data, args.out, **options, **onnx,
                                            address=args.address, skip=done)
        else:
            from service.batch.predict import predict_folder

            summary = predict_folder(args.model, args.data, args.out, **options, **onnx, skip=done)
    where = f" on {summary['actors']} Ray actor(s)" if args.ray else ""
    kept = f" ({len(done)} kept from the interrupted run)" if args.resume else ""
    print(f"predict: {summary['frames']} frames, {summary['objects']} objects{where}{kept} -> {Path(args.out)}")
    return 0
