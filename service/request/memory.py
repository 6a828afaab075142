"""Per-request memory: a byte budget checked before decoding, and heap trimming after the work.

:func:`request_bytes` estimates what one /detect holds at its peak from the headers alone: both
images decoded at their bit depth and channel count and converted to RGB8
(:func:`service.request.images.decode_bytes`), both resized copies and float32 network inputs, and the
network's activations (``bytes_per_pixel`` per network-input pixel; about 420-500 B for the lite
model with onnxruntime's arena off). Over ``max_request_bytes`` the
request is a 413 before any pixel is decoded, so memory per request is bounded whatever the input
policy makes of a large image.

:func:`release_memory` hands freed heap pages back to the system (glibc ``malloc_trim``): the
decoded images and tensors of a large pair are freed, but glibc keeps them in its arenas, and
resident memory would stay at the largest request's peak. The trim walks the whole heap (about
2 ms of CPU per /detect measured here), so requests call :func:`release_memory_soon`: one daemon
thread trims after them, off their critical path (a burst of requests gets one trim at its end,
not one each).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import threading
from functools import lru_cache

from service.errors import too_large
from service.request.images import ImageHeader, decode_bytes


def request_bytes(left: ImageHeader, right: ImageHeader, resized: tuple[int, int], padded: tuple[int, int],
                  bytes_per_pixel: int) -> int:
    """Peak bytes of one pair: decode + RGB8 of both, resized + network inputs of both, activations."""
    (rw, rh), (pw, ph) = resized, padded
    inputs = 2 * (rw * rh * 3 + 3 * pw * ph * 4)
    return decode_bytes(left) + decode_bytes(right) + inputs + pw * ph * int(bytes_per_pixel)


def check_budget(needed: int, budget: int, padded: tuple[int, int]) -> None:
    if needed > budget:
        raise too_large("left", f"left/right: this pair needs about {needed // 2**20} MiB (network input "
                                f"{padded[0]}x{padded[1]}), over the per-request memory budget of "
                                f"{budget // 2**20} MiB; send smaller images")


@lru_cache(maxsize=1)
def _malloc_trim():
    name = ctypes.util.find_library("c")
    try:
        return getattr(ctypes.CDLL(name), "malloc_trim", None) if name else None
    except OSError:
        return None


def release_memory() -> None:
    """Return free heap pages to the system where the C library can (glibc); a no-op elsewhere."""
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


class _Trimmer:
    """A daemon thread running :func:`release_memory` whenever it is asked to (asks coalesce)."""

    def __init__(self) -> None:
        self._wanted = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def ask(self) -> None:
        if _malloc_trim() is None:
            return
        with self._lock:  # started lazily: each uvicorn worker process gets its own
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._loop, name="malloc-trim", daemon=True)
                self._thread.start()
        self._wanted.set()

    def _loop(self) -> None:
        while True:
            self._wanted.wait()
            self._wanted.clear()
            release_memory()


_TRIMMER = _Trimmer()


def release_memory_soon() -> None:
    """:func:`release_memory` in the background, after the caller has moved on."""
    _TRIMMER.ask()
