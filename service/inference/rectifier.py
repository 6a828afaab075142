"""Rectification of raw pairs for the service: one :class:`geometry.rectification.Rectification` per
calibration and image size, computed once and kept in a small LRU cache (its maps are the costly
part: about 11 MB for a 1280x720 pair). A calibration that is refused is never cached.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

from geometry.rectification import Rectification, rectify
from geometry.stereo_calibration import StereoCalibration


class RectificationCache:
    """At most ``max_entries`` rectifications, the least recently used dropped first; thread-safe
    (two requests with a new calibration may both compute it: the second result is kept)."""

    def __init__(self, max_entries: int = 4) -> None:
        self.max_entries = max(1, int(max_entries))
        self._entries: OrderedDict[tuple, Rectification] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, calibration: StereoCalibration, width: int, height: int) -> Rectification:
        """The rectification of ``calibration`` for ``width`` x ``height`` pairs (``CalibrationError``
        for one that cannot be used: nothing is cached then)."""
        key = (calibration.key(), int(width), int(height))
        with self._lock:
            found = self._entries.get(key)
            if found is not None:
                self._entries.move_to_end(key)
                self.hits += 1
                return found
            self.misses += 1
        made = rectify(calibration, width, height)
        with self._lock:
            self._entries[key] = made
            self._entries.move_to_end(key)
            while len(self._entries) > self.max_entries:
                self._entries.popitem(last=False)
        return made

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    @property
    def nbytes(self) -> int:
        with self._lock:
            return sum(r.nbytes for r in self._entries.values())
