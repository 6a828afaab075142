"""Uploaded images: size from the PNG/JPEG header first (no decompression bomb), then OpenCV decode.

:func:`read_header` reads width, height, bit depth and channels from a PNG ``IHDR`` chunk or a
JPEG ``SOF`` segment without decompressing anything, so that :func:`check_limits` can refuse an
oversized image before its pixels are allocated. :func:`decode_rgb8` then decodes with OpenCV
(8 or 16 bit; gray, RGB or RGBA) and converts with :func:`geometry.dataset.to_rgb8`.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from geometry.dataset import DatasetError, to_rgb8
from service.errors import ServiceError, invalid_image, too_large

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SOI = b"\xff\xd8"
# Start-of-frame markers carrying the frame size (all SOFn except DHT C4, JPG C8 and DAC CC).
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_JPEG_NO_LENGTH = {0x01, *range(0xD0, 0xD9)}  # TEM, RST0-7, SOI: markers without a length field
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}  # colour type -> channels after palette expansion


@dataclass(frozen=True)
class ImageHeader:
    """What the file header says: ``format`` "png" | "jpeg", pixels, bit depth, channels."""

    format: str
    width: int
    height: int
    bit_depth: int
    channels: int


def read_header(data: bytes, field: str) -> ImageHeader:
    """Parse the header of PNG or JPEG bytes. Raises a 400 :class:`ServiceError` on anything else."""
    if not data:
        raise ServiceError(400, "empty_file", f"{field}: the uploaded file is empty", field)
    if data.startswith(PNG_SIGNATURE):
        return _png_header(data, field)
    if data.startswith(JPEG_SOI):
        return _jpeg_header(data, field)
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
    return ImageHeader("png", width, height, bit_depth, _PNG_CHANNELS[colour_type])


def _jpeg_header(data: bytes, field: str) -> ImageHeader:
    pos, n = 2, len(data)
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            raise invalid_image(field, "corrupt JPEG marker stream")
        while pos < n and data[pos] == 0xFF:  # fill bytes
            pos += 1
        if pos >= n:
            break
        marker = data[pos]
        pos += 1
        if marker in _JPEG_NO_LENGTH:
            continue
        if marker in (0xD9, 0xDA):  # end of image or start of scan before any frame header
            break
        if pos + 2 > n:
            break
        length = int.from_bytes(data[pos:pos + 2], "big")
        if length < 2:
            raise invalid_image(field, "corrupt JPEG segment length")
        if marker in _JPEG_SOF:
            seg = data[pos + 2:pos + 8]
            if len(seg) < 6:
                break
            precision = seg[0]
            height = int.from_bytes(seg[1:3], "big")
            width = int.from_bytes(seg[3:5], "big")
            channels = seg[5]
            if width == 0 or height == 0 or channels == 0:
                raise invalid_image(field, "JPEG with an invalid frame header")
            return ImageHeader("jpeg", width, height, precision, channels)
        pos += length
    raise invalid_image(field, "JPEG without a frame header (truncated or corrupt)")


def check_limits(header: ImageHeader, field: str, *, max_pixels: int, max_side: int) -> None:
    """413 unless ``width * height <= max_pixels`` and both sides ``<= max_side``."""
    if header.width > max_side or header.height > max_side:
        raise too_large(field, f"{field}: {header.width}x{header.height} exceeds the side limit "
                               f"of {max_side} px")
    if header.width * header.height > max_pixels:
        raise too_large(field, f"{field}: {header.width}x{header.height} = "
                               f"{header.width * header.height} pixels exceeds the limit of {max_pixels}")


def decode_rgb8(data: bytes, header: ImageHeader, field: str) -> np.ndarray:
    """Decode to (H, W, 3) uint8 RGB (16 bit scaled, gray replicated, alpha dropped)."""
    buf = np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise invalid_image(field, f"cannot decode the {header.format.upper()} data (truncated or corrupt)")
    if img.shape[:2] != (header.height, header.width):
        raise invalid_image(field, f"decoded size {img.shape[1]}x{img.shape[0]} differs from the header's "
                                   f"{header.width}x{header.height}")
    try:
        return to_rgb8(img)
    except DatasetError as exc:
        raise invalid_image(field, str(exc)) from None


def decode_pair(left_data: bytes, left_header: ImageHeader, right_data: bytes, right_header: ImageHeader
                ) -> tuple[np.ndarray, np.ndarray]:
    """Decode left and right at once (OpenCV releases the GIL: the pair costs about one decode)."""
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="decode") as pool:
        right_future = pool.submit(decode_rgb8, right_data, right_header, "right")
        left = decode_rgb8(left_data, left_header, "left")
        right = right_future.result()
    return left, right
