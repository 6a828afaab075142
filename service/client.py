"""A Python client of ``POST /detect``: ``DetectClient(url).detect(left, right, calib=...)``.

Images may be paths, encoded PNG/JPEG bytes or numpy arrays ((H, W) gray or (H, W, 3) RGB, uint8 or
uint16; (H, W, 4) RGBA), which are sent as lossless PNG. The camera is either ``calib`` (a KITTI calib
file's or an OpenCV stereo calibration's path, its bytes, a :class:`geometry.calib.KittiCalib` or a
:class:`geometry.calib.RectifiedStereo`)
or ``intrinsics`` (a mapping with ``fx, fy, cx, cy, baseline``: pixels and metres).

``detect`` returns the response schema's models (:class:`service.schemas.DetectResponse`),
``detect_document`` the JSON exactly as the server sent it, ``detect_kitti`` the KITTI result lines,
``detect_png`` the rendered picture. A 503 (model still loading, or the server saturated) is retried
after the server's ``Retry-After`` (capped by ``max_retry_wait_s``), and so is a refused connection; any
other error answer raises :class:`DetectAPIError` carrying the API's JSON error. Every error of this
module is a ``ValueError`` so that ``stereo-rcnn detect --url`` reports it in one line (exit 2).
"""

from __future__ import annotations

import email.utils
import os
import time
from collections.abc import Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Union

import cv2
import httpx
import numpy as np

from geometry.calib import KittiCalib, RectifiedStereo
from geometry.kitti.records import DEFAULT_KITTI_SCORE
from service.schemas import DetectResponse, ErrorDetail, ModelDocument, Ready

ImageInput = Union[str, os.PathLike, bytes, np.ndarray]
CalibInput = Union[str, os.PathLike, bytes, KittiCalib, RectifiedStereo]

_INTRINSICS = ("fx", "fy", "cx", "cy", "baseline")


def _query(fmt: str, align: bool | None, score_threshold: float | None, min_score_3d: float | None) -> dict[str, str]:
    """The /detect query of a call (parameters left out are the server's defaults)."""
    query = {"format": fmt}
    if align is not None:
        query["align"] = "true" if align else "false"
    for name, value in (("score_threshold", score_threshold), ("min_score_3d", min_score_3d)):
        if value is not None:
            query[name] = repr(float(value))
    return query


class DetectClientError(ValueError):
    """Base of the client's errors."""


class DetectConnectionError(DetectClientError):
    """The server could not be reached (after the retries) or did not answer in time."""


class DetectAPIError(DetectClientError):
    """The API answered with an error: ``status``, and its JSON ``error`` (``code``, ``message``, ``field``)."""

    def __init__(self, status: int, error: ErrorDetail, body: Any = None) -> None:
        self.status = status
        self.error = error
        self.code = error.code
        self.message = error.message
        self.field = error.field
        self.body = body
        super().__init__(f"{status} {error.code}: {error.message}")


def _image_part(image: ImageInput, name: str) -> tuple[str, bytes, str]:
    """(filename, bytes, content type) of one image argument."""
    if isinstance(image, np.ndarray):
        return f"{name}.png", encode_png(image, name), "image/png"
    if isinstance(image, (bytes, bytearray, memoryview)):
        return f"{name}.png", bytes(image), "application/octet-stream"
    if isinstance(image, (str, os.PathLike)):
        path = Path(image)
        if not path.is_file():
            raise DetectClientError(f"{name}: no such file: {path}")
        return path.name, path.read_bytes(), "application/octet-stream"
    raise DetectClientError(f"{name}: expected a path, bytes or a numpy array, got {type(image).__name__}")


def encode_png(image: np.ndarray, name: str = "image") -> bytes:
    """(H, W) / (H, W, 1) gray, (H, W, 3) RGB or (H, W, 4) RGBA, uint8 or uint16 -> PNG bytes."""
    if image.dtype not in (np.uint8, np.uint16):
        raise DetectClientError(f"{name}: expected a uint8 or uint16 array, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] in (3, 4):
        image = image[:, :, [2, 1, 0, 3][: image.shape[2]]]  # OpenCV writes BGR(A)
    elif image.ndim != 2:
        raise DetectClientError(f"{name}: expected (H, W), (H, W, 3) or (H, W, 4), got shape {image.shape}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image))
    if not ok:
        raise DetectClientError(f"{name}: cannot encode the array as PNG")
    return buf.tobytes()


def _calib_part(calib: CalibInput) -> tuple[str, bytes, str]:
    if isinstance(calib, RectifiedStereo):
        calib = calib.to_kitti_calib()
    if isinstance(calib, KittiCalib):
        return "calib.txt", calib.to_text().encode(), "text/plain"
    if isinstance(calib, (bytes, bytearray)):
        return "calib.txt", bytes(calib), "text/plain"
    if isinstance(calib, (str, os.PathLike)):
        path = Path(calib)
        if not path.is_file():
            raise DetectClientError(f"calib: no such file: {path}")
        return path.name, path.read_bytes(), "text/plain"
    raise DetectClientError(f"calib: expected a path, bytes, KittiCalib or RectifiedStereo, "
                            f"got {type(calib).__name__}")


def retry_after_s(value: str | None, *, now: datetime | None = None) -> float | None:
    """Seconds to wait from a ``Retry-After`` header (delta-seconds or an HTTP date); None if absent or bad."""
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=timezone.utc)
    return max(0.0, (when - (now or datetime.now(timezone.utc))).total_seconds())


def _api_error(resp: httpx.Response) -> DetectAPIError:
    try:
        body = resp.json()
        return DetectAPIError(resp.status_code, ErrorDetail.model_validate(body["error"]), body)
    except (ValueError, KeyError, TypeError):  # not the API's JSON: a proxy's page, for example
        text = resp.text.strip().splitlines()[0][:200] if resp.text.strip() else resp.reason_phrase
        return DetectAPIError(resp.status_code, ErrorDetail(code=f"http_{resp.status_code}", message=text), None)


class DetectClient:
    """Client of one stereo-rcnn server; use it as a context manager or call :meth:`close`.

    ``timeout`` (seconds) bounds each HTTP exchange; ``retries`` is how many times a 503 or a refused
    connection is retried. The wait before a retry is the server's ``Retry-After`` or else
    ``backoff_s * 2**attempt``, capped at ``max_retry_wait_s``. ``transport`` and ``sleep`` are for tests.
    """

    def __init__(self, url: str, *, timeout: float = 60.0, retries: int = 3, backoff_s: float = 0.5,
                 max_retry_wait_s: float = 30.0, transport: httpx.BaseTransport | None = None,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if retries < 0:
            raise DetectClientError(f"retries must be >= 0, got {retries}")
        self.url = url.rstrip("/")
        self.retries = retries
        self.backoff_s = backoff_s
        self.max_retry_wait_s = max_retry_wait_s
        self._sleep = sleep
        self._http = httpx.Client(base_url=self.url, timeout=timeout, transport=transport)

    def __enter__(self) -> "DetectClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    # -- the API ---------------------------------------------------------------------------------

    def detect(self, left: ImageInput, right: ImageInput, *, calib: CalibInput | None = None,
               intrinsics: Mapping[str, float] | None = None, align: bool | None = None,
               score_threshold: float | None = None, min_score_3d: float | None = None) -> DetectResponse:
        """The objects of one pair as the response schema's models (``objects`` at or above the
        thresholds, ``uncertain`` below them: docs/SERVICE.md)."""
        return DetectResponse.model_validate(self.detect_document(
            left, right, calib=calib, intrinsics=intrinsics, align=align, score_threshold=score_threshold,
            min_score_3d=min_score_3d))

    def detect_document(self, left: ImageInput, right: ImageInput, *, calib: CalibInput | None = None,
                        intrinsics: Mapping[str, float] | None = None, align: bool | None = None,
                        score_threshold: float | None = None, min_score_3d: float | None = None) -> dict[str, Any]:
        """The JSON document as the server sent it."""
        query = _query("json", align, score_threshold, min_score_3d)
        return self._post_detect(left, right, calib, intrinsics, query).json()

    def detect_kitti(self, left: ImageInput, right: ImageInput, *, calib: CalibInput | None = None,
                     intrinsics: Mapping[str, float] | None = None, align: bool | None = None,
                     score_threshold: float | None = None, min_score_3d: float | None = None,
                     kitti_score: str = DEFAULT_KITTI_SCORE) -> str:
        """KITTI result lines (16 fields), one per object of ``objects``, scored by the 3D confidence
        (``kitti_score="3d"``, the default; the detection score for a model without one) or by the
        detection score (``"detection"``)."""
        query = {**_query("kitti", align, score_threshold, min_score_3d), "kitti_score": kitti_score}
        return self._post_detect(left, right, calib, intrinsics, query).text

    def detect_png(self, left: ImageInput, right: ImageInput, *, calib: CalibInput | None = None,
                   intrinsics: Mapping[str, float] | None = None, align: bool | None = None,
                   score_threshold: float | None = None, min_score_3d: float | None = None) -> bytes:
        """The left image with the 3D boxes of ``objects`` and a bird's-eye view beside it, PNG bytes."""
        query = _query("png", align, score_threshold, min_score_3d)
        return self._post_detect(left, right, calib, intrinsics, query).content

    def ready(self) -> Ready:
        """``GET /readyz`` (raises :class:`DetectAPIError` with 503 while the model loads; not retried)."""
        return Ready.model_validate(self._send("GET", "/readyz", retry=False).json())

    def model(self) -> ModelDocument:
        """``GET /v1/model``: the served model's metadata."""
        return ModelDocument.model_validate(self._send("GET", "/v1/model").json())

    # -- plumbing --------------------------------------------------------------------------------

    def _post_detect(self, left: ImageInput, right: ImageInput, calib: CalibInput | None,
                     intrinsics: Mapping[str, float] | None, query: Mapping[str, str]) -> httpx.Response:
        files: dict[str, tuple[str, bytes, str]] = {"left": _image_part(left, "left"),
                                                    "right": _image_part(right, "right")}
        data: dict[str, str] = {}
        if (calib is None) == (intrinsics is None):
            raise DetectClientError(f"give exactly one of calib or intrinsics ({', '.join(_INTRINSICS)})")
        if calib is not None:
            files["calib"] = _calib_part(calib)
        else:
            missing = [k for k in _INTRINSICS if k not in intrinsics]
            if missing:
                raise DetectClientError(f"intrinsics: missing {', '.join(missing)}")
            data = {k: repr(float(intrinsics[k])) for k in _INTRINSICS}
        return self._send("POST", "/detect", params=dict(query), files=files, data=data)

    def _send(self, method: str, path: str, *, retry: bool = True, **kwargs: Any) -> httpx.Response:
        attempts = self.retries + 1 if retry else 1
        for attempt in range(attempts):
            last = attempt == attempts - 1
            try:
                resp = self._http.request(method, path, **kwargs)
            except httpx.ConnectError as exc:
                if last:
                    raise DetectConnectionError(f"cannot reach {self.url}{path}: {exc}") from None
                self._sleep(self._wait_s(attempt, None))
                continue
            except httpx.TimeoutException:
                # not retried: a slow server is busy, and the same request again would add to its queue
                raise DetectConnectionError(f"{self.url}{path} did not answer within the timeout") from None
            except httpx.HTTPError as exc:
                raise DetectConnectionError(f"{self.url}{path}: {exc}") from None
            if resp.status_code == 503 and not last:
                self._sleep(self._wait_s(attempt, resp.headers.get("retry-after")))
                continue
            if resp.status_code >= 400:
                raise _api_error(resp)
            return resp
        raise AssertionError("unreachable")  # pragma: no cover

    def _wait_s(self, attempt: int, retry_after: str | None) -> float:
        wait = retry_after_s(retry_after)
        if wait is None:
            wait = self.backoff_s * 2 ** attempt
        return min(wait, self.max_retry_wait_s)
