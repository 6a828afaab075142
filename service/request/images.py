"""Uploaded images: a structural check of the PNG/JPEG stream first, then OpenCV decode.

:func:`read_header` walks the file's structure without decompressing anything: the PNG chunks up to
the image data (``IHDR`` first, no animation ``acTL``), or every JPEG marker segment to the
end-of-image marker, the entropy-coded data of each scan included (exactly one frame header, at most
``max_scans`` scans, no hierarchical ``DHP``/``EXP``, no second image after ``EOI`` as in MPO files).
The header's width, height, bit depth and channels let :func:`check_limits` refuse an oversized image
before its pixels are allocated and let :func:`decode_bytes` size the request's memory.

The walk is not the only guard: the decoders themselves refuse images over the pixel and side limits
from their own headers (``OPENCV_IO_MAX_IMAGE_*``, see :mod:`service.request.decoder_env`), and the decoded
size must equal the walk's. :func:`decode_rgb8` decodes with OpenCV (8 or 16 bit; gray, RGB or RGBA)
straight to RGB8 (``IMREAD_COLOR_RGB``: the decoder writes the final layout, no BGR result, no
channel flip copy); the pixels equal those of ``IMREAD_UNCHANGED`` + :func:`geometry.kitti.dataset.to_rgb8`
(what the training and evaluation readers use) for every PNG and JPEG kind, which a test checks.
EXIF orientation is ignored, as ``IMREAD_UNCHANGED`` does: a rotated image would no longer match
its calibration.
"""

from __future__ import annotations

import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from geometry.kitti.dataset import DatasetError, to_rgb8
from service.errors import ServiceError, invalid_image, too_large

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SOI = b"\xff\xd8"
# Start-of-frame markers carrying the frame size (all SOFn except DHT C4, JPG C8 and DAC CC).
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_JPEG_NO_LENGTH = {0x01, *range(0xD0, 0xD8)}  # TEM, RST0-7: markers without a length field
_JPEG_SOS, _JPEG_EOI, _JPEG_SOI_MARKER = 0xDA, 0xD9, 0xD8
_JPEG_HIERARCHICAL = {0xDE, 0xDF}  # DHP, EXP: several frames make one image
# Segments with a length that a baseline/progressive/lossless decoder reads: DHT, DAC, DQT, DNL,
# DRI, APPn, COM (plus SOFn and SOS above). Any other code is refused rather than skipped: libjpeg
# would not skip it the same way (it reads FF00 as a stuffed byte and scans on for the next marker,
# so a "segment" behind FF00 can hide a frame header from a walk that trusts its length).
_JPEG_SEGMENTS = {0xC4, 0xCC, 0xDB, 0xDC, 0xDD, *range(0xE0, 0xF0), 0xFE}
# A marker: 0xFF (plus fill bytes) and a code; inside a scan 0xFF00 is a stuffed byte and RSTn
# belong to the scan, so the scan ends at the first other marker (libjpeg reads it the same way).
_MARKER_AT = re.compile(rb"\xff+(.)", re.DOTALL)
_SCAN_END = re.compile(rb"\xff+[^\x00\xd0-\xd7\xff]")
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}  # colour type -> channels after palette expansion
DEFAULT_MAX_SCANS = 64
# OpenCV >= 4.10 decodes to RGB itself (about 12 % less CPU per PNG pair than BGR + flip, measured in
# docs/BENCHMARKS.md); older releases take the UNCHANGED + to_rgb8 path, same pixels.
_DECODE_FLAGS = (cv2.IMREAD_COLOR_RGB | cv2.IMREAD_IGNORE_ORIENTATION if hasattr(cv2, "IMREAD_COLOR_RGB")
                 else cv2.IMREAD_UNCHANGED)
# Segments (JPEG) or chunks (PNG) walked before giving up: real files have tens; millions of tiny
# ones would make the walk itself the slow part.
MAX_SEGMENTS = 4096


@dataclass(frozen=True)
class ImageHeader:
    """What the file says: ``format`` "png" | "jpeg", pixels, bit depth, channels, JPEG scans."""

    format: str
    width: int
    height: int
    bit_depth: int
    channels: int
    scans: int = 1

    @property
    def pixels(self) -> int:
        return self.width * self.height


def read_header(data: bytes, field: str, *, max_scans: int = DEFAULT_MAX_SCANS) -> ImageHeader:
    """Check the structure of PNG or JPEG bytes and return their header; 400 (413 for too many scans)."""
    if not data:
        raise ServiceError(400, "empty_file", f"{field}: the uploaded file is empty", field)
    if data.startswith(PNG_SIGNATURE):
        return _png_header(data, field)
    if data.startswith(JPEG_SOI):
        return _jpeg_header(data, field, max_scans)
    raise invalid_image(field, "not a PNG or JPEG image")


def _png_header(data: bytes, field: str) -> ImageHeader:
    ihdr = data[8:33]
    if len(ihdr) < 25 or ihdr[4:8] != b"IHDR" or int.from_bytes(ihdr[0:4], "big") != 13:
        raise invalid_image(field, "PNG without a valid IHDR chunk")
    width = int.from_bytes(ihdr[8:12], "big")
    height = int.from_bytes(ihdr[12:16], "big")
    bit_depth, colour_type = ihdr[16], ihdr[17]
    if width == 0 or height == 0 or colour_type not in _PNG_CHANNELS or bit_depth not in (1, 2, 4, 8, 16):
        raise invalid_image(field, "PNG with an invalid IHDR chunk")
    pos, n = 33, len(data)
    for _ in range(MAX_SEGMENTS):
        if pos + 8 > n:
            raise invalid_image(field, "truncated PNG (no image data)")
        length = int.from_bytes(data[pos:pos + 4], "big")
        kind = data[pos + 4:pos + 8]
        if kind == b"IDAT":
            _png_complete(data, pos, field)
            return ImageHeader("png", width, height, bit_depth, _PNG_CHANNELS[colour_type])
        if kind == b"acTL":
            raise invalid_image(field, "animated PNG (several frames); send one frame")
        if kind in (b"IHDR", b"IEND"):
            raise invalid_image(field, f"PNG with {kind.decode()} before the image data")
        pos += 12 + length
    raise invalid_image(field, f"PNG with more than {MAX_SEGMENTS} chunks before the image data")


# chunks from the first IDAT to IEND: a 32 MiB image in chunks of 320 bytes; writers use 8-64 KiB
MAX_PNG_DATA_CHUNKS = 100_000


def _png_complete(data: bytes, pos: int, field: str) -> None:
    """Walk the chunks from the first IDAT at ``pos`` to IEND (their headers only): a file cut short
    is refused here, not left to the decoder (whose library writes its complaint to stderr)."""
    n = len(data)
    for _ in range(MAX_PNG_DATA_CHUNKS):
        if pos + 12 > n:
            raise invalid_image(field, "truncated PNG (the file ends inside its image data)")
        length = int.from_bytes(data[pos:pos + 4], "big")
        if data[pos + 4:pos + 8] == b"IEND":
            return
        pos += 12 + length
    raise invalid_image(field, f"PNG with more than {MAX_PNG_DATA_CHUNKS} chunks of image data")


def _jpeg_header(data: bytes, field: str, max_scans: int) -> ImageHeader:
    n = len(data)
    pos = 2
    frame: tuple[int, int, int, int] | None = None
    scans = 0
    for _ in range(MAX_SEGMENTS):
        m = _MARKER_AT.match(data, pos)
        if m is None:
            if pos >= n - 1:
                raise invalid_image(field, "truncated JPEG (no end-of-image marker)")
            raise invalid_image(field, "corrupt JPEG marker stream")
        marker, pos = m.group(1)[0], m.end()
        if marker == _JPEG_EOI:
            break
        if marker == _JPEG_SOI_MARKER:
            raise invalid_image(field, "JPEG with a second start-of-image marker")
        if marker in _JPEG_NO_LENGTH:
            continue
        if marker in _JPEG_HIERARCHICAL:
            raise invalid_image(field, "hierarchical JPEG (several frames) is not supported")
        if marker not in _JPEG_SEGMENTS and marker not in _JPEG_SOF and marker != _JPEG_SOS:
            raise invalid_image(field, f"JPEG with an unexpected marker 0xFF{marker:02X}")
        if pos + 2 > n:
            raise invalid_image(field, "truncated JPEG (no end-of-image marker)")
        length = int.from_bytes(data[pos:pos + 2], "big")
        if length < 2 or pos + length > n:
            raise invalid_image(field, "corrupt or truncated JPEG segment")
        if marker in _JPEG_SOF:
            if frame is not None:
                raise invalid_image(field, "JPEG with more than one frame header (SOF)")
            seg = data[pos + 2:pos + length]
            if len(seg) < 6:
                raise invalid_image(field, "JPEG with a short frame header")
            frame = (int.from_bytes(seg[3:5], "big"), int.from_bytes(seg[1:3], "big"), seg[0], seg[5])
            if frame[0] == 0 or frame[1] == 0 or frame[3] == 0:
                raise invalid_image(field, "JPEG with an invalid frame header")
        elif marker == _JPEG_SOS:
            if frame is None:
                raise invalid_image(field, "JPEG scan before the frame header")
            scans += 1
            if scans > max_scans:
                raise too_large(field, f"{field}: JPEG with more than {max_scans} scans (decode work is bounded)")
            end = _SCAN_END.search(data, pos + length)
            if end is None:
                raise invalid_image(field, "truncated JPEG (no end-of-image marker)")
            pos = end.start()
            continue
        pos += length
    else:
        raise invalid_image(field, f"JPEG with more than {MAX_SEGMENTS} marker segments")
    if frame is None:
        raise invalid_image(field, "JPEG without a frame header")
    if scans == 0:
        raise invalid_image(field, "JPEG without image data (no scan)")
    if data.find(b"\xff\xd8\xff", pos) >= 0:
        raise invalid_image(field, "JPEG with a second image after its end (multi-picture files are not supported)")
    width, height, precision, channels = frame
    return ImageHeader("jpeg", width, height, precision, channels, scans)


def check_limits(header: ImageHeader, field: str, *, max_pixels: int, max_side: int,
                 max_scan_pixels: int | None = None) -> None:
    """413 unless ``width * height <= max_pixels``, both sides ``<= max_side`` and (JPEG)
    ``scans * width * height <= max_scan_pixels``: each progressive scan walks every block of the
    frame, so the decode time grows with scans times pixels, not with the file's size."""
    if header.width > max_side or header.height > max_side:
        raise too_large(field, f"{field}: {header.width}x{header.height} exceeds the side limit "
                               f"of {max_side} px")
    if header.pixels > max_pixels:
        raise too_large(field, f"{field}: {header.width}x{header.height} = "
                               f"{header.pixels} pixels exceeds the limit of {max_pixels}")
    if max_scan_pixels is not None and header.scans * header.pixels > max_scan_pixels:
        raise too_large(field, f"{field}: {header.scans} JPEG scans of {header.pixels} pixels exceed the "
                               f"decode work limit of {max_scan_pixels} scan-pixels")


def decode_bytes(header: ImageHeader) -> int:
    """Upper bound of the bytes that decoding one image to RGB8 holds at once.

    OpenCV's ``IMREAD_UNCHANGED`` result (2 bytes a sample above 8 bit; gray+alpha comes out as
    BGRA), the 16-to-8-bit temporary of ``to_rgb8``, and the RGB8 copy."""
    sample = 2 if header.bit_depth > 8 else 1
    if header.format == "jpeg":  # CMYK/YCCK is decoded to 4 channels before the conversion to BGR
        channels = 1 if header.channels == 1 else max(3, min(header.channels, 4))
    else:
        channels = {1: 1, 2: 4, 3: 3, 4: 4}[header.channels]
    decoded = header.pixels * channels * sample
    return decoded * (2 if sample == 2 else 1) + header.pixels * 3


def decode_rgb8(data: bytes, header: ImageHeader, field: str) -> np.ndarray:
    """Decode to (H, W, 3) uint8 RGB (16 bit scaled, gray replicated, alpha dropped)."""
    buf = np.frombuffer(data, dtype=np.uint8)
    try:
        img = cv2.imdecode(buf, _DECODE_FLAGS)
    except cv2.error as exc:
        if "CV_IO_MAX_IMAGE" in str(exc):  # the decoder's own header is over the process limits
            raise too_large(field, f"{field}: the decoder refused the image's size (over the pixel or "
                                   "side limit)") from None
        raise invalid_image(field, f"cannot decode the {header.format.upper()} data") from None
    if img is None:
        raise invalid_image(field, f"cannot decode the {header.format.upper()} data (truncated or corrupt)")
    if img.shape[:2] != (header.height, header.width):
        raise invalid_image(field, f"decoded size {img.shape[1]}x{img.shape[0]} differs from the header's "
                                   f"{header.width}x{header.height}")
    if _DECODE_FLAGS != cv2.IMREAD_UNCHANGED:
        return img
    try:
        return to_rgb8(img)
    except DatasetError as exc:
        raise invalid_image(field, str(exc)) from None


def decode_pair(left_data: bytes, left_header: ImageHeader, right_data: bytes, right_header: ImageHeader
                ) -> tuple[np.ndarray, np.ndarray]:
    """Decode left and right at once (OpenCV releases the GIL: the pair costs about one decode).

    The right image goes to one process-wide pool: a pool per request would start and join a
    thread on every call."""
    right_future = _DECODE_POOL.submit(decode_rgb8, right_data, right_header, "right")
    left = decode_rgb8(left_data, left_header, "left")
    return left, right_future.result()


# Decodes of the right images of concurrent requests; more workers than cores buys nothing.
_DECODE_POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="decode")
