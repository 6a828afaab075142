"""Pydantic models of the HTTP JSON contract (docs/SERVICE.md); they also feed the OpenAPI page."""

from __future__ import annotations

from typing import Optional

from pydantic import BaseModel, ConfigDict, Field

# A result value that is not a finite number (a failed estimate) is written as null
# (service.inference.results): every float of an object is nullable in the schema too.
NFloat = Optional[float]


class Keypoints(BaseModel):
    perspective_u: NFloat = Field(description="u of the perspective keypoint, left-image pixels")
    perspective_corner: int = Field(ge=0, le=3, description="bottom corner index (geometry.boxes3d order)")
    boundary_u: list[NFloat] = Field(min_length=2, max_length=2,
                                     description="u of the left and right boundary keypoints, left-image pixels")


class Dimensions(BaseModel):
    height: NFloat = Field(description="metres")
    width: NFloat = Field(description="metres")
    length: NFloat = Field(description="metres")


class EstimateNotes(BaseModel):
    """How the 3D box was solved."""

    truncated_edges: list[str] = Field(description="box edges treated as cut by the image border "
                                                   "(x1 y1 x2 y2 of the left box, right x1/x2 of the right)")
    keypoint_used: Optional[bool] = Field(None, description="whether the perspective keypoint took part")
    retried: Optional[bool] = Field(None, description="solved again without the keypoint (first solve failed "
                                                      "or was implausible)")
    dimensions_fitted: Optional[bool] = Field(None, description="width and length measured from the images "
                                                                "(docs/GEOMETRY.md 1c) instead of the network's")
    note: Optional[str] = Field(None, description="e.g. why the keypoint was dropped")


class DroppedObject(BaseModel):
    """A detection whose 3D box is not reported, and why."""

    class_: str = Field(alias="class")
    score: NFloat
    box_left: list[NFloat] = Field(min_length=4, max_length=4)
    box_right: list[NFloat] = Field(min_length=4, max_length=4)
    status: str = Field(description='"not_converged", "invalid_input" or "implausible"')
    reason: str


class DetectedObject(BaseModel):
    """One 3D object; pixels are the submitted images', 3D values in the calibration's ``rect`` frame."""

    model_config = ConfigDict(populate_by_name=True, extra="allow")

    class_: str = Field(alias="class", description="class name from the model's metadata")
    score: NFloat = Field(description="detection score: how likely a car of this class is there")
    score_3d: Optional[NFloat] = Field(
        None, description="3D confidence: the probability that the 3D box overlaps the car with IoU >= the "
                          "model's target (0.7), from how the box was solved; null for a model without a "
                          "fitted confidence or without dense alignment")
    depth_interval_m: Optional[list[NFloat]] = Field(
        None, min_length=2, max_length=2,
        description="[lo, hi] metres: a 90 % interval of the box's depth z, calibrated per distance on training "
                    "frames; null where not aligned or for a model without fitted intervals")
    box_left: list[NFloat] = Field(min_length=4, max_length=4, description="x1 y1 x2 y2, left-image pixels")
    box_right: list[NFloat] = Field(min_length=4, max_length=4, description="x1 y1 x2 y2, right-image pixels")
    keypoints: Keypoints
    dimensions: Dimensions
    location: list[NFloat] = Field(min_length=3, max_length=3,
                                   description="bottom centre x y z (m) in rect (KITTI label convention)")
    rotation_y: NFloat = Field(description="yaw about the rect y axis, radians")
    alpha: NFloat = Field(description="observation angle, radians")
    depth_coarse: NFloat = Field(description="z of the estimator before dense alignment, metres")
    aligned: bool = Field(description="whether dense alignment refined the depth")
    corners: list[list[NFloat]] = Field(min_length=8, max_length=8,
                                        description="8 corners in rect, metres (0-3 bottom, 4-7 top)")
    corners_left: Optional[list[list[NFloat]]] = Field(
        None, min_length=8, max_length=8,
        description="the 8 corners projected into the left image, [u, v] pixels, same order as corners; "
                    "null when a corner is closer than 0.1 m to the camera plane")
    estimate: Optional[EstimateNotes] = None


class ImageSize(BaseModel):
    width: int
    height: int


class ModelSummary(BaseModel):
    name: str
    version: str
    preset: str


class Timing(BaseModel):
    """Milliseconds per stage of this request."""

    model_config = ConfigDict(extra="allow")

    decode: float
    preprocess: float
    network: float
    estimate: float
    align: float
    total: float


class Thresholds(BaseModel):
    score: Optional[float] = Field(None, description="minimum detection score of `objects` (null: none)")
    score_3d: Optional[float] = Field(None, description="minimum 3D confidence of `objects` (null: none applied)")
    score_3d_skipped: Optional[str] = Field(None, description="why the 3D threshold did not apply (no 3D confidence)")


class Rectified(BaseModel):
    width: int
    height: int
    P1: list[list[float]] = Field(description="3x4 projection matrix of the rectified left image (cv2.stereoRectify)")
    P2: list[list[float]] = Field(description="3x4 projection matrix of the rectified right image")
    valid_fraction: float = Field(description="share of the rectified image both cameras fully cover (alpha=1)")


class DetectResponse(BaseModel):
    objects: list[DetectedObject] = Field(description="the 3D boxes at or above `thresholds`: likely right")
    uncertain: list[DetectedObject] = Field(default_factory=list,
                                            description="solved 3D boxes below `thresholds` (same fields)")
    thresholds: Optional[Thresholds] = None
    frame: str = Field("rect", description="the frame of the 3D values: `rect` (the calibration's rectified frame) "
                                           "or `raw_left` (the raw left camera of an OpenCV stereo calibration)")
    rectified: Optional[Rectified] = Field(None, description="for a raw pair: the rectified images, in which "
                                                             "box_left / box_right are")
    dropped: list[DroppedObject] = Field(default_factory=list,
                                         description="detections whose 3D box is not reported, with the reason")
    image: ImageSize
    model: ModelSummary
    timing_ms: Timing


class ErrorDetail(BaseModel):
    code: str
    message: str
    field: Optional[str] = None


class ErrorResponse(BaseModel):
    error: ErrorDetail


class Health(BaseModel):
    status: str


class Ready(BaseModel):
    status: str
    model: Optional[str] = None


class ModelDocument(BaseModel):
    """GET /v1/model: the model's metadata."""

    model_config = ConfigDict(extra="allow")

    name: str
    version: str
    preset: str
    backend: dict | None = None
    precision: str | None = None
    classes: list[str]
    input_policy: dict
    dimension_priors: dict
    box_silhouette: dict | None = None
    confidence_3d: dict | None = Field(
        None, description="the fitted 3D confidence (target_iou, min_score_3d: the recommended minimum, "
                          "fitted_on), null for a model without one")
    depth_interval: dict | None = Field(
        None, description="the fitted depth intervals (coverage, quantiles per distance bucket and "
                          "confidence band), null for a model without them")
    keypoint_gating: bool | None = Field(None, description="whether the keypoint score gates the keypoint")
    outputs: list[str] | None = Field(None, description="the ONNX graph's output names, in order")
    config: dict
    training: dict
    exporter_version: str
    sha256: str
    size_bytes: int
    file: str


ERROR_RESPONSES = {
    400: {"model": ErrorResponse, "description": "an upload is not a decodable PNG/JPEG or is empty"},
    408: {"model": ErrorResponse, "description": "the upload was slower than the minimum rate or too long"},
    413: {"model": ErrorResponse, "description": "body, image, scan, calibration or memory limit exceeded"},
    415: {"model": ErrorResponse, "description": "not multipart/form-data, or a part is not an image"},
    422: {"model": ErrorResponse, "description": "missing/invalid field or calibration, size mismatch"},
    503: {"model": ErrorResponse, "description": "model not loaded yet, or saturated (see Retry-After)"},
}
