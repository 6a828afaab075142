"""Write a file in the release's own format: ``{'epoch', 'model', 'optimizer', 'uncert'}`` saved
by ``torch.save`` in the legacy (non-zip) format of PyTorch 0.3/0.4, with Python 2 strings
(BINSTRING opcodes of raw bytes, which Python 3 reads back only with ``encoding='latin1'``).

No copy of the released weights is needed to exercise the whole path (import, export, serve):
:func:`save_release_file` of :func:`model.official.importer.random_release_state` gives a file
that ``stereo-rcnn import-official`` reads exactly as it reads the release (tests, benchmarks).
"""

from __future__ import annotations

import pickle
import struct
import types
from pathlib import Path

import torch


class _Py2Pickler(pickle._Pickler):
    """Writes str as Python 2 did (SHORT_BINSTRING/BINSTRING of latin1 bytes)."""

    dispatch = dict(pickle._Pickler.dispatch)

    def _save_py2_str(self, obj):
        data = obj.encode("latin1")
        if len(data) < 256:
            self.write(pickle.SHORT_BINSTRING + bytes([len(data)]) + data)
        else:
            self.write(pickle.BINSTRING + struct.pack("<i", len(data)) + data)
        self.memoize(obj)

    dispatch[str] = _save_py2_str


# torch.save's pickle_module protocol: a module-like object with Pickler and dump
_PY2_PICKLE = types.SimpleNamespace(
    __name__="py2_pickle", Pickler=_Py2Pickler, dump=lambda obj, f, protocol=2: _Py2Pickler(f, protocol).dump(obj))


def save_release_file(path: str | Path, state: dict[str, torch.Tensor], *, epoch: int = 13) -> None:
    """``state`` (a release-layout state_dict) as the release saved it: the ``model`` entry beside
    an epoch, an empty optimizer state and the six uncertainty weights (``uncert``)."""
    torch.save({"epoch": epoch, "model": state, "optimizer": {"state": {}, "param_groups": []},
                "uncert": torch.full((6,), -1.0)}, str(path), pickle_module=_PY2_PICKLE, pickle_protocol=2,
               _use_new_zipfile_serialization=False)


__all__ = ["save_release_file"]
