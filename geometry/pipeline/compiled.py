"""How the geometry's compiled kernels are built (:mod:`geometry.pipeline.match_kernels`,
:mod:`geometry.pipeline.solver_kernels`): numba, one thread, cached on disk.

A function with an explicit signature is compiled when its module is imported (about 11 s for all
of them on 2 cores), or loaded from numba's cache (about 0.5 s): next to the package where its
folder is writable, else in ``NUMBA_CACHE_DIR``, else in the temporary folder (a read-only install).
An install may ship the compiled kernels: ``STEREO_RCNN_NUMBA_SEED`` names a cache folder made with
the same ``NUMBA_CPU_NAME`` (the serving image's, for any x86-64-v3 CPU), whose files are copied
into the writable cache folder before numba looks there. No ``parallel``: a server runs requests in several threads, and numba's default
thread pool may not be entered from two at once.
"""

from __future__ import annotations

import os
import tempfile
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


def njit(*args, **kwargs):
    """``numba.njit`` with the on-disk cache, releasing the GIL (the kernels touch no Python object:
    another request's geometry can run meanwhile)."""
    return numba.njit(*args, cache=True, nogil=True, **kwargs)


def kernel_array(values, dtype) -> np.ndarray:
    """``values`` as the kernels' explicit signatures take them: C-contiguous, writable, of
    ``dtype`` (the array itself when it already is; a read-only or strided one is copied)."""
    return np.require(values, dtype=dtype, requirements=("C", "W"))
