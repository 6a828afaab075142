"""How the geometry's compiled kernels are built (:mod:`geometry.pipeline.match_kernels`,
:mod:`geometry.pipeline.region_kernels`, :mod:`geometry.pipeline.solver_kernels`): numba, one
thread, cached on disk.

A kernel has an explicit signature and is compiled on its first call, or by :func:`compile_all`
(a :class:`service.inference.detector.Detector` calls it when created: no first-request stall),
about 15 s for all of them on 2 cores, or loaded from numba's cache (about 1 s): next to the
package where its folder is writable, else in ``NUMBA_CACHE_DIR``, else in the temporary folder (a
read-only install). Importing the geometry compiles nothing (``stereo-rcnn evaluate --help`` stays
instant). An install may ship the compiled kernels: ``STEREO_RCNN_NUMBA_SEED`` names a cache folder
made with the same ``NUMBA_CPU_NAME`` (the serving image's, for any x86-64-v3 CPU), whose files are
copied into the writable cache folder before numba looks there. No ``parallel``: a server runs
requests in several threads, and numba's default thread pool may not be entered from two at once.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import tempfile
import threading
from pathlib import Path

import numba
import numpy as np


def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=folder).close()
        return True
    except OSError:
        return False


def _seed_cache(seed: Path, cache: Path) -> None:
    """Copy the files of ``seed`` missing from ``cache`` (each written whole, then renamed: other
    processes may be reading the cache)."""
    for src in seed.rglob("*"):
        dst = cache / src.relative_to(seed)
        if src.is_file() and not dst.exists():
            dst.parent.mkdir(parents=True, exist_ok=True)
            part = dst.with_name(f".{dst.name}.{os.getpid()}")
            part.write_bytes(src.read_bytes())
            os.replace(part, dst)


if not numba.config.CACHE_DIR and not _writable(Path(__file__).parent / "__pycache__"):
    numba.config.CACHE_DIR = os.path.join(tempfile.gettempdir(), "stereo-rcnn-numba")
if os.environ.get("STEREO_RCNN_NUMBA_SEED") and numba.config.CACHE_DIR:
    try:
        _seed_cache(Path(os.environ["STEREO_RCNN_NUMBA_SEED"]), Path(numba.config.CACHE_DIR))
    except OSError:  # no seed, or no room: the kernels are compiled instead
        pass


_KERNEL_MODULES = ("geometry.pipeline.match_kernels", "geometry.pipeline.region_kernels",
                   "geometry.pipeline.solver_kernels")
_KERNELS: list["Kernel"] = []
_POLICY = {"cache": True, "nogil": True}
_COMPILE_LOCK = threading.Lock()


class Kernel:
    """A numba function with an explicit signature, compiled (or loaded from the cache) when it is
    first called or by :func:`compile_all`; called like the function."""

    def __init__(self, function, signature: str, options: dict) -> None:
        self.function, self.signature, self.options = function, signature, {**_POLICY, **options}
        self._dispatcher = None
        self.__doc__, self.__name__ = function.__doc__, function.__name__
        function.__qualname__ = cache_name(function.__qualname__, self.options)
        _KERNELS.append(self)

    @property
    def dispatcher(self):
        if self._dispatcher is None:
            with _COMPILE_LOCK:
                if self._dispatcher is None:
                    self._dispatcher = numba.njit(self.signature, **self.options)(self.function)
        return self._dispatcher

    @property
    def compiled(self) -> bool:
        return self._dispatcher is not None

    def __call__(self, *args):
        return self.dispatcher(*args)


def cache_name(name: str, options: dict) -> str:
    """``name`` with a fingerprint of the compile options. numba keys its cache files on a function's
    module, name and source, not on its options: in the name, the fingerprint keeps a build made with
    other options (say, one holding the GIL) from being loaded after they change."""
    canonical = json.dumps({k: sorted(v) if isinstance(v, (set, frozenset)) else v for k, v in sorted(options.items())})
    return f"{name}_{hashlib.sha1(canonical.encode()).hexdigest()[:8]}"


def njit(*args, **kwargs):
    """``@njit(signature, **options)``: a :class:`Kernel`; ``@njit`` or ``@njit(**options)``: a helper
    the kernels call (compiled into them). Both use the on-disk cache and release the GIL (the kernels
    touch no Python object: another request's geometry can run meanwhile)."""
    if args and isinstance(args[0], str):
        return lambda function: Kernel(function, args[0], kwargs)
    return numba.njit(*args, **_POLICY, **kwargs)


def compile_all() -> None:
    """Compile (or load from the cache) every kernel now."""
    for name in _KERNEL_MODULES:
        importlib.import_module(name)
    for kernel in _KERNELS:
        kernel.dispatcher


def kernel_array(values, dtype) -> np.ndarray:
    """``values`` as the kernels' explicit signatures take them: C-contiguous, writable, of
    ``dtype`` (the array itself when it already is; a read-only or strided one is copied)."""
    return np.require(values, dtype=dtype, requirements=("C", "W"))
