"""POST /detect: a stereo pair and its calibration in, 3D objects out (docs/SERVICE.md).

Checks run cheapest first, and all of them before any pixel is decoded: content type (415), the
body limit and read deadline (413, 408, in :class:`service.request.middleware.BodyLimitMiddleware`), missing
or mistyped fields (422), the parts' content types (415), the calibration's caps and format (413,
422, parsed in a worker thread), the images' structure walk (400; scans 413), sizes against the
limits (413), left/right size mismatch and a size too small for the network (422), the camera rules
of :mod:`service.request.calibration` (422) and the memory budget of :mod:`service.request.memory` (413). The place
in the bounded inference queue (503 when full) is taken before all of that, before the body is even
read (:class:`service.request.middleware.AdmissionMiddleware`); here the request waits for a slot (and skips
the work if its client left meanwhile), then decode + network + geometry run in a worker thread.
"""

from __future__ import annotations

import time
from typing import Literal

import anyio.to_thread
import numpy as np
from fastapi import APIRouter, Depends, File, Form, Query, Request, UploadFile
from fastapi.responses import PlainTextResponse, Response

from geometry.calib import RectifiedStereo
from geometry.errors import CalibrationError
from geometry.kitti.records import DEFAULT_KITTI_SCORE, KITTI_SCORES
from geometry.stereo_calibration import StereoCalibration
from service.request.calibration import camera_from_text, check_camera, read_calib_bytes
from service.deps import get_app_settings, get_detector, get_limiter, get_metrics, get_rectifier, require_multipart
from service.inference.rectifier import RectificationCache
from service.inference.detector import Detector
from service.inference.input_policy import InputSizeError
from service.errors import ServiceError, calibration_error
from service.request.images import ImageHeader, check_limits, decode_pair, read_header
from service.request.limits import InferenceLimiter, client_gone
from service.request.memory import check_budget, release_memory_soon, request_bytes
from service.request.middleware import ARRIVAL_KEY
from service.inference.answer import PairCamera, answer_document, pair_camera, run_pair
from service.inference.results import report_thresholds, result_kitti_text
from service.schemas import ERROR_RESPONSES, DetectResponse
from service.settings import ServiceSettings
from service.telemetry import ServiceMetrics
from service.inference.visualize import render_png

router = APIRouter(tags=["detect"])

_IMAGE_TYPES = {"image/png", "image/jpeg", "image/jpg", "image/pjpeg", "application/octet-stream", ""}
_INTRINSICS = ("fx", "fy", "cx", "cy", "baseline")


def _check_part_type(upload: UploadFile, field: str) -> None:
    ctype = (upload.content_type or "").split(";", 1)[0].strip().lower()
    if ctype not in _IMAGE_TYPES:
        raise ServiceError(415, "unsupported_media_type",
                           f"{field}: expected image/png or image/jpeg, got {ctype!r}", field)


def camera_from_form(calib_text: str | None, intrinsics: dict[str, float | None]
                     ) -> RectifiedStereo | StereoCalibration:
    """The pair's camera from a calib text (KITTI: rectified; OpenCV stereo calibration: raw), or from
    fx, fy, cx, cy, baseline (422 otherwise)."""
    given = [k for k, v in intrinsics.items() if v is not None]
    if calib_text is not None:
        if given:
            raise ServiceError(422, "invalid_field",
                               f"give either calib or {', '.join(_INTRINSICS)}, not both", given[0])
        return camera_from_text(calib_text, "calib")
    if not given:
        raise ServiceError(422, "missing_field",
                           f"calib (a KITTI calib file with P2 and P3) or {', '.join(_INTRINSICS)} is required",
                           "calib")
    missing = [k for k in _INTRINSICS if intrinsics[k] is None]
    if missing:
        raise ServiceError(422, "missing_field", f"{missing[0]}: required with the other intrinsics",
                           missing[0])
    try:
        return RectifiedStereo.from_intrinsics(intrinsics["fx"], intrinsics["fy"], intrinsics["cx"],
                                               intrinsics["cy"], intrinsics["baseline"])
    except CalibrationError as exc:
        bad = next((k for k in _INTRINSICS if not np.isfinite(intrinsics[k])
                    or intrinsics[k] < 0 or (intrinsics[k] == 0 and k in ("fx", "fy", "baseline"))), "fx")
        raise calibration_error(exc, bad) from None


async def _read_calib(calib: UploadFile | str | None, settings: ServiceSettings) -> str | None:
    if calib is None:
        return None
    # a file part is read only up to one byte past the cap, whatever was uploaded
    raw = calib.encode() if isinstance(calib, str) else await calib.read(settings.max_calib_bytes + 1)
    return await anyio.to_thread.run_sync(lambda: read_calib_bytes(
        raw, max_bytes=settings.max_calib_bytes, max_lines=settings.max_calib_lines))


def _image_headers(left_bytes: bytes, right_bytes: bytes, settings: ServiceSettings
                   ) -> tuple[ImageHeader, ImageHeader]:
    """The structure walks and limits of both images (a worker thread: they touch every byte)."""
    headers = []
    for field, data in (("left", left_bytes), ("right", right_bytes)):
        header = read_header(data, field, max_scans=settings.max_jpeg_scans)
        check_limits(header, field, max_pixels=settings.max_pixels, max_side=settings.max_side,
                     max_scan_pixels=settings.max_scan_pixels)
        headers.append(header)
    return headers[0], headers[1]


def _pipeline(detector: Detector, left_bytes: bytes, left_header: ImageHeader, right_bytes: bytes,
              right_header: ImageHeader, camera: PairCamera, align: bool, keep_left: bool = False):
    """Decode and answer (runs in a worker thread).

    Returns (DetectResult, stage times in ms, the submitted left RGB image if ``keep_left``
    (format=png) else None)."""
    try:
        t0 = time.perf_counter()
        left, right = decode_pair(left_bytes, left_header, right_bytes, right_header)
        decode_ms = (time.perf_counter() - t0) * 1e3
        result, timing = run_pair(detector, left, right, camera, align=align)
        del right
        kept_left = left if keep_left else None
        del left  # freed before the heap is trimmed unless the picture needs it
        return result, {"decode": decode_ms, **timing}, kept_left
    finally:
        release_memory_soon()


# the same endpoint under both paths: /v1/detect names the API version (docs/SERVICE.md, "Versions")
DETECT_PATHS = ("/detect", "/v1/detect")
_DETECT_ROUTE = dict(
    response_model=DetectResponse, responses={**ERROR_RESPONSES, 200: {
        "content": {"text/plain": {"example": "Car -1 -1 -1.57 478 180 555 252 1.5 1.6 3.9 -2 1.65 15 -1.7 0.8"},
                    "image/png": {}},
        "description": "the objects (format=json), KITTI result lines (format=kitti) or the left image "
                       "with the 3D boxes and a bird's-eye view (format=png)"}},
    summary="3D objects in a stereo pair (rectified, or raw with its OpenCV stereo calibration)",
    dependencies=[Depends(require_multipart)], form_limits={"max_fields": 16, "max_files": 8})


@router.post(DETECT_PATHS[1], operation_id="detect_v1", **_DETECT_ROUTE)
@router.post(DETECT_PATHS[0], operation_id="detect", **_DETECT_ROUTE)
async def detect(
    request: Request,
    left: UploadFile = File(..., description="left image, PNG or JPEG (8/16 bit, gray/RGB/RGBA)"),
    right: UploadFile = File(..., description="right image, same size as left"),
    calib: UploadFile | str | None = File(None, description="KITTI calib file with P2 and P3 (a rectified pair), or an "
                                          "OpenCV stereo calibration (YAML/XML/JSON with K1 D1 K2 D2 R T: a raw pair, "
                                          "rectified here)"),
    fx: float | None = Form(None, description="focal length x, pixels (instead of calib)"),
    fy: float | None = Form(None, description="focal length y, pixels"),
    cx: float | None = Form(None, description="principal point x, pixels"),
    cy: float | None = Form(None, description="principal point y, pixels"),
    baseline: float | None = Form(None, description="stereo baseline, metres"),
    score_threshold: float | None = Query(None, ge=0.0, le=1.0, description="minimum detection score of `objects`: "
                                          "objects below it are listed in `uncertain`"),
    min_score_3d: float | None = Query(None, ge=0.0, le=1.0, description="minimum 3D confidence (`score_3d`) of "
                                       "`objects`: below it in `uncertain` (default: the model's recommendation; "
                                       "skipped with align=false)"),
    align: bool | None = Query(None, description="dense alignment (default true)"),
    format: Literal["json", "kitti", "png"] = Query("json", description="json document, KITTI result lines or "
                                                                       "the rendered picture"),
    kitti_score: Literal[KITTI_SCORES] = Query(
        DEFAULT_KITTI_SCORE, description="format=kitti: the lines' score, the 3D confidence (score_3d, the default; the "
                          "detection score for a model without one) or the detection score"),
    detector: Detector = Depends(get_detector),
    settings: ServiceSettings = Depends(get_app_settings),
    limiter: InferenceLimiter = Depends(get_limiter),
    rectifier: RectificationCache = Depends(get_rectifier),
    metrics: ServiceMetrics = Depends(get_metrics),
):
    t_start = time.perf_counter()
    _check_part_type(left, "left")
    _check_part_type(right, "right")
    calib_text = await _read_calib(calib, settings)
    intrinsics = {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "baseline": baseline}
    camera = await anyio.to_thread.run_sync(camera_from_form, calib_text, intrinsics)
    left_bytes = await left.read()
    right_bytes = await right.read()
    lh, rh = await anyio.to_thread.run_sync(_image_headers, left_bytes, right_bytes, settings)
    if (lh.width, lh.height) != (rh.width, rh.height):
        raise ServiceError(422, "size_mismatch", f"left is {lh.width}x{lh.height} but right is "
                                                 f"{rh.width}x{rh.height}; they must be the same size", "right")
    try:  # a raw rig is rectified here, its maps cached per calibration and size
        pair = await anyio.to_thread.run_sync(pair_camera, camera, lh.width, lh.height, rectifier)
    except CalibrationError as exc:
        raise calibration_error(exc, "calib") from None
    stereo = pair.stereo
    try:
        detector.check_input_size(lh.width, lh.height, stereo.fx)
    except InputSizeError as exc:
        raise ServiceError(422, "image_too_small", f"left: {exc}", "left") from None
    # one rule set for calib files and intrinsics fields, now that the image size is known
    check_camera(stereo, lh.width, lh.height, from_form=calib_text is None)
    policy = detector.info.input_policy.for_camera(stereo.fx)
    resized = policy.resized_size(lh.width, lh.height)
    padded = policy.padded_size(*resized)
    check_budget(request_bytes(lh, rh, resized, padded, settings.network_bytes_per_pixel),
                 settings.max_request_bytes, padded)
    do_align = settings.align if align is None else align
    thresholds = report_thresholds(detector.info, settings.score_threshold if score_threshold is None else score_threshold,
                                   settings.min_score_3d if min_score_3d is None else min_score_3d)
    # the request was admitted to the bounded queue before its body was read (AdmissionMiddleware)
    result, timing, left_rgb = await limiter.run(_pipeline, detector, left_bytes, lh, right_bytes, rh, pair,
                                                 do_align, format == "png", client_gone=lambda: client_gone(request))
    timing["total"] = (time.perf_counter() - t_start) * 1e3
    arrival = request.scope.get(ARRIVAL_KEY)
    if arrival is not None:  # before the handler: the upload, multipart parsing, the dependencies
        timing = {"receive": (t_start - arrival) * 1e3, **timing}
    metrics.observe_timing(timing)
    metrics.objects.inc(int(result.objects.valid.sum()))
    if format == "kitti":
        return PlainTextResponse(result_kitti_text(result, detector.info, kitti_score, thresholds),
                                 headers=_server_timing(timing))
    document = answer_document(result, detector, timing, pair, thresholds)
    if format == "png":
        t_render = time.perf_counter()
        png = await anyio.to_thread.run_sync(render_png, left_rgb, document, pair.projector)  # draws `objects` only
        timing["render"] = (time.perf_counter() - t_render) * 1e3
        return Response(png, media_type="image/png", headers=_server_timing(timing))
    return document


def _server_timing(timing: dict[str, float]) -> dict[str, str]:
    """The stage times as a ``Server-Timing`` header, for the answers that have no JSON body."""
    return {"Server-Timing": ", ".join(f"{k};dur={v:.1f}" for k, v in timing.items())}
