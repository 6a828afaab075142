"""Presets: one frozen dataclass describes a whole Stereo R-CNN (network, targets, training defaults).

``get_preset(name)`` returns ``tiny`` (tests; trains in minutes on a CPU), ``lite`` (the CPU
serving default), ``paper`` (ResNet-101, 600 px short side, as published), ``official`` (the
network of the authors' released KITTI weights, inference only: model/official/) or
``official-tiny`` (the same structure at a reduced width, for tests).
``dataclasses.asdict(cfg)`` is what checkpoints and ONNX metadata store; ``config_from_dict``
rebuilds the frozen dataclass from it (JSON lists become tuples again, unknown keys are errors).

Pixel quantities (anchor sizes, minimum box sizes, the RoI canonical size) are in *network-input*
pixels, i.e. after the input policy's resize.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from geometry.pipeline.input_policy import camera_scale, resize_factor


BOX_TARGETS = ("label", "projected", "both")


@dataclass(frozen=True)
class StereoRCNNConfig:
    # --- identity -------------------------------------------------------------------------------
    name: str = "custom"
    classes: tuple[str, ...] = ("Car",)
    # (h, w, l) metres per class, same order as ``classes``; dimensions are regressed as
    # log(d / prior).
    dimension_priors: tuple[tuple[float, float, float], ...] = ((1.5, 1.6, 3.9),)
    # (left, top, right, bottom) per class: the fractions of the projected 3D box's width / height
    # by which a label box lies inside it (geometry/pipeline/silhouette.py). ``train`` measures it on the
    # training labels; None (a config that was never trained here) leaves boxes as they are.
    box_silhouette: tuple[tuple[float, float, float, float], ...] | None = None
    # what the box head regresses (model/targets.py): "label" (the annotated 2D boxes, i.e. the
    # visible silhouette) or "projected" (the 3D box's projection, clipped to the image: the box the
    # 3D estimator models, so the network learns the silhouette per car instead of the geometry
    # assuming the class's median). Either way the model *outputs* label-style boxes: a
    # "projected" model maps its boxes with ``box_silhouette`` at the end of its postprocess, and the
    # geometry maps them back exactly, so the output contract does not depend on this field.
    # "both": a second regressor learns the projected boxes beside the label ones; the label boxes
    # stay the 2D result and the projected ones (the optional ``projected_boxes_*`` outputs) go to
    # the geometry instead of the label boxes widened by the class's median silhouette.
    box_target: str = "label"

    # "stereo-rcnn" (this project's network, model/stereo_rcnn.py) or "official" (the released
    # network, model/official/; inference only)
    architecture: str = "stereo-rcnn"

    # --- input policy (docs/CONTRACTS.md): resize by ``input_scale`` or to ``short_side``
    # (capped by ``max_side``), then pad bottom/right to ``pad_multiple``. RGB 0-255 enters the
    # network; BGR mean subtraction happens inside it.
    input_scale: float | None = None
    # with input_scale: each camera is resized by input_scale * reference_focal_px / its focal
    # length (geometry.pipeline.input_policy.camera_scale), so the network sees every lens alike
    reference_focal_px: float | None = None
    short_side: int | None = 600
    max_side: int | None = 2000
    pad_multiple: int = 32
    pixel_mean_bgr: tuple[float, float, float] = (102.9801, 115.9465, 122.7717)
    # how the graph normalises its RGB 0-255 input: "caffe_bgr" (BGR minus ``pixel_mean_bgr``, no
    # std: the original's Caffe ResNet) or "imagenet_rgb" (RGB / 255, minus ``pixel_mean_rgb``,
    # divided by ``pixel_std_rgb``: what torchvision's ImageNet weights expect)
    normalization: str = "caffe_bgr"
    pixel_mean_rgb: tuple[float, float, float] = (0.485, 0.456, 0.406)
    pixel_std_rgb: tuple[float, float, float] = (0.229, 0.224, 0.225)

    # --- backbone + FPN -------------------------------------------------------------------------
    backbone_depth: int = 101          # 18, 34, 50 or 101
    width_multiplier: float = 1.0      # scales every ResNet stage's channels
    # "frozen_bn" (ImageNet init), "gn" (from scratch), "bn", "affine" (a trained GroupNorm frozen
    # into a per-channel scale and shift: model/freeze_norm.py)
    norm: str = "frozen_bn"
    fpn_channels: int = 256

    # --- anchors / stereo RPN -------------------------------------------------------------------
    anchor_sizes: tuple[int, ...] = (32, 64, 128, 256, 512)   # one per level P2..P6
    anchor_ratios: tuple[float, ...] = (0.5, 1.0, 2.0)        # h / w
    rpn_channels: int = 512            # per-image 3x3 conv; the 1x1 layers see 2x this
    rpn_fg_iou: float = 0.7
    rpn_bg_iou: float = 0.3
    rpn_batch_per_image: int = 512
    rpn_positive_fraction: float = 0.5
    rpn_nms_iou: float = 0.7
    rpn_pre_nms_top_n_train: int = 12000
    rpn_pre_nms_top_n_test: int = 6000
    rpn_post_nms_top_n_train: int = 2000
    rpn_post_nms_top_n_test: int = 300
    rpn_min_size: float = 1.0
    # proposals with an objectness probability <= this never enter NMS (0 = all; a small value
    # makes the greedy NMS loop short once the RPN has learned what background looks like)
    rpn_score_thresh: float = 0.0
    # a negative anchor (or background RoI) covered more than this by an ignored region
    # (DontCare, Van) is not used as a negative
    ignore_ioa: float = 0.5

    # --- R-CNN heads ----------------------------------------------------------------------------
    box_roi_size: int = 7
    roi_sampling_ratio: int = 2
    roi_canonical_size: float = 224.0  # level k = floor(4 + log2(sqrt(wh) / canonical))
    fc_dim: int = 2048
    # the box head's dimension and viewpoint outputs also see the RoI pair's box geometry (aspect
    # ratios, size per pixel of disparity: model.roi_heads.box_geometry_features); off in every
    # preset (the shipped lite weights lack it, and 4,500 iterations with it grown in did not beat
    # them: docs/MODEL.md); scripts/grow_checkpoint.py adds it to a checkpoint
    box_geometry_features: bool = False
    box_fg_iou: float = 0.5
    box_bg_iou_lo: float = 0.1
    box_batch_per_image: int = 512
    box_positive_fraction: float = 0.25
    box_coder_weights: tuple[float, float, float, float] = (10.0, 10.0, 5.0, 5.0)  # u, v, w, h
    box_score_thresh: float = 0.05
    box_nms_iou: float = 0.3
    detections_per_image: int = 100
    keypoint_roi_size: int = 14
    keypoint_channels: int = 256
    keypoint_num_convs: int = 6
    keypoint_bins: int = 28            # 2 * 2x upsampling of the 14x14 RoI

    # --- training defaults (CLI flags override) -------------------------------------------------
    optimizer: str = "sgd"             # "sgd" (paper) or "adamw"
    lr: float = 1e-3
    momentum: float = 0.9
    weight_decay: float = 5e-4
    lr_step_epochs: int = 5            # lr x0.1 every this many epochs (SGD schedule)
    epochs: int = 20
    batch_size: int = 1
    warmup_iters: int = 200
    flip: bool = True
    grad_clip: float = 10.0
    min_box_height_px: float = 0.0     # in original pixels; smaller GT cars are ignored regions

    # ------------------------------------------------------------------------------------------
    def silhouette_array(self) -> np.ndarray:
        """(C, 4) ``box_silhouette`` as float64 (zeros where it is None)."""
        if self.box_silhouette is None:
            return np.zeros((len(self.classes), 4))
        return np.array(self.box_silhouette, dtype=np.float64)

    @property
    def num_classes(self) -> int:
        """Foreground classes (labels are 1-based; 0 is background)."""
        return len(self.classes)

    @property
    def input_policy(self) -> dict:
        """The ``stereo_rcnn.input_policy`` metadata dict of docs/CONTRACTS.md."""
        policy = {"scale": self.input_scale, "short_side": self.short_side, "max_side": self.max_side,
                  "pad_multiple": self.pad_multiple, "color": "RGB", "range": [0, 255]}
        if self.reference_focal_px is not None:
            policy["reference_focal_px"] = self.reference_focal_px
        return policy

    def resize_factor(self, width: int, height: int, focal_px: float | None = None) -> float:
        """The factor by which a (width, height) image of a camera of focal length ``focal_px`` is
        resized before entering the network (``focal_px`` only matters with ``reference_focal_px``)."""
        if self.reference_focal_px is not None:
            if focal_px is None:
                raise ValueError("this preset resizes by the camera's focal length: focal_px is needed")
            return camera_scale(self.input_scale, self.reference_focal_px, focal_px)
        return resize_factor(width, height, scale=self.input_scale, short_side=self.short_side,
                             max_side=self.max_side)

    def __post_init__(self) -> None:
        if self.backbone_depth not in (18, 34, 50, 101):
            raise ValueError(f"backbone_depth must be 18, 34, 50 or 101, got {self.backbone_depth}")
        if self.norm not in ("frozen_bn", "gn", "bn", "affine"):
            raise ValueError(f"norm must be frozen_bn, gn, bn or affine, got {self.norm!r}")
        if len(self.anchor_sizes) != 5:
            raise ValueError("anchor_sizes needs one size per FPN level P2..P6 (5)")
        if len(self.dimension_priors) != len(self.classes):
            raise ValueError("dimension_priors needs one (h, w, l) per class")
        if self.box_silhouette is not None:
            if len(self.box_silhouette) != len(self.classes) or any(len(s) != 4 for s in self.box_silhouette):
                raise ValueError("box_silhouette needs one (left, top, right, bottom) per class")
            if not all(0.0 <= v <= 0.3 for s in self.box_silhouette for v in s):
                raise ValueError(f"box_silhouette fractions must lie in [0, 0.3], got {self.box_silhouette}")
        if self.box_target not in BOX_TARGETS:
            raise ValueError(f"box_target must be one of {', '.join(BOX_TARGETS)}, got {self.box_target!r}")
        if self.architecture not in ("stereo-rcnn", "official"):
            raise ValueError(f"architecture must be stereo-rcnn or official, got {self.architecture!r}")
        if self.normalization not in ("caffe_bgr", "imagenet_rgb"):
            raise ValueError(f"normalization must be caffe_bgr or imagenet_rgb, got {self.normalization!r}")
        if self.optimizer not in ("sgd", "adamw"):
            raise ValueError(f"optimizer must be sgd or adamw, got {self.optimizer!r}")
        if (self.input_scale is None) == (self.short_side is None):
            raise ValueError("set exactly one of input_scale and short_side")
        if self.reference_focal_px is not None and not (self.input_scale is not None and self.reference_focal_px > 0):
            raise ValueError("reference_focal_px needs input_scale and must be positive")


# torchvision's ImageNet ResNet-101 initialises the backbone (model.backbone.load_backbone_weights)
PAPER = StereoRCNNConfig(name="paper", normalization="imagenet_rgb")

# The released network (HKUST-Aerial-Robotics/Stereo-RCNN, stereo_rcnn_*_6477.pth): test-time
# settings of its lib/model/utils/config.py and test_net.py. Ratios are h / w here; the release's
# [0.5, 1, 2] are w / h, so the same anchors in the same order are (2, 1, 0.5). Its dimension mean
# (w, h, l) = (1.6, 1.5, 4.0) is (h, w, l) = (1.5, 1.6, 4.0). No padding: the release feeds the
# resized image as is, and its RoI scales depend on the exact feature map sizes.
OFFICIAL = StereoRCNNConfig(
    name="official", architecture="official", short_side=600, max_side=None, pad_multiple=1,
    dimension_priors=((1.5, 1.6, 4.0),), anchor_ratios=(2.0, 1.0, 0.5),
    rpn_pre_nms_top_n_test=6000, rpn_post_nms_top_n_test=300, rpn_nms_iou=0.7, rpn_min_size=0.0,
    box_score_thresh=0.05, box_nms_iou=0.3, detections_per_image=300,
    box_roi_size=7, keypoint_roi_size=14, keypoint_bins=28, fc_dim=2048, keypoint_channels=256,
    keypoint_num_convs=6, box_coder_weights=(10.0, 10.0, 5.0, 5.0), flip=False)


LITE = StereoRCNNConfig(
    name="lite", input_scale=0.6, short_side=None, max_side=None,
    backbone_depth=18, width_multiplier=0.5, norm="gn", fpn_channels=64,
    anchor_sizes=(16, 32, 64, 128, 256), rpn_channels=64,
    rpn_pre_nms_top_n_train=600, rpn_pre_nms_top_n_test=400, rpn_score_thresh=0.01,
    rpn_post_nms_top_n_train=512, rpn_post_nms_top_n_test=100,
    rpn_batch_per_image=256, roi_canonical_size=134.4,
    fc_dim=256, box_bg_iou_lo=0.0, box_batch_per_image=128, detections_per_image=50,
    keypoint_channels=64, keypoint_num_convs=4,
    optimizer="adamw", lr=1e-3, weight_decay=1e-4, epochs=20, warmup_iters=100, min_box_height_px=10.0)

TINY = StereoRCNNConfig(
    name="tiny", input_scale=0.5, short_side=None, max_side=None,
    backbone_depth=18, width_multiplier=0.25, norm="gn", fpn_channels=32,
    anchor_sizes=(16, 32, 64, 128, 256), rpn_channels=32,
    rpn_pre_nms_top_n_train=150, rpn_pre_nms_top_n_test=200, rpn_score_thresh=0.01,
    rpn_post_nms_top_n_train=256, rpn_post_nms_top_n_test=100,
    rpn_batch_per_image=256, roi_canonical_size=112.0,
    fc_dim=256, box_bg_iou_lo=0.0, box_batch_per_image=128, box_positive_fraction=0.5,
    box_nms_iou=0.4, detections_per_image=50,
    keypoint_channels=32, keypoint_num_convs=2,
    optimizer="adamw", lr=2e-3, weight_decay=1e-4, epochs=20, warmup_iters=50, min_box_height_px=10.0)

# The same structure (ResNet-101 blocks, every layer of the release) at 1/8 of the width: the
# parity tests run it on a CPU in seconds.
OFFICIAL_TINY = dataclasses.replace(
    OFFICIAL, name="official-tiny", width_multiplier=0.125, fpn_channels=32, rpn_channels=32, fc_dim=64,
    keypoint_channels=16)

PRESETS: dict[str, StereoRCNNConfig] = {"tiny": TINY, "lite": LITE, "paper": PAPER, "official": OFFICIAL,
                                        "official-tiny": OFFICIAL_TINY}


def get_preset(name: str) -> StereoRCNNConfig:
    """A preset by name; raises ``ValueError`` naming the known presets otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}") from None


def config_to_dict(cfg: StereoRCNNConfig) -> dict:
    """``dataclasses.asdict`` plus ``"preset"`` (the name), as stored in checkpoints."""
    d = dataclasses.asdict(cfg)
    d["preset"] = cfg.name
    return d


def config_from_dict(d: dict) -> StereoRCNNConfig:
    """Rebuild a config from ``asdict`` output (possibly through JSON). ``"preset"`` is accepted and
    ignored (it repeats ``name``); any other unknown key raises ``ValueError``."""
    known = {f.name: f for f in dataclasses.fields(StereoRCNNConfig)}
    unknown = sorted(set(d) - set(known) - {"preset"})
    if unknown:
        raise ValueError(f"unknown config keys {unknown}")
    kwargs = {}
    for key, value in d.items():
        if key == "preset":
            continue
        kwargs[key] = _tupleize(value)
    return StereoRCNNConfig(**kwargs)


def replace(cfg: StereoRCNNConfig, **changes) -> StereoRCNNConfig:
    """A copy with some fields changed (``dataclasses.replace``, re-validated)."""
    return dataclasses.replace(cfg, **changes)


def _tupleize(value):
    if isinstance(value, list):
        return tuple(_tupleize(v) for v in value)
    return value


__all__ = ["BOX_TARGETS", "StereoRCNNConfig", "PRESETS", "get_preset", "config_to_dict", "config_from_dict", "replace"]
