"""The compiled kernels' cache (geometry/pipeline/compiled.py): a shipped cache folder
(``STEREO_RCNN_NUMBA_SEED``) spares a fresh process the compilation, as in the serving image."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tests.support import REPO

PROBE = ("import json, geometry.pipeline.match_kernels as m; s = m.ssd_sums.stats; "
         "print(json.dumps([sum(s.cache_hits.values()), sum(s.cache_misses.values())]))")


def _hits_and_misses(env: dict[str, str]) -> list[int]:
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=300, check=True,
                         cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO), **env})
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_seed_cache_is_loaded_instead_of_compiled(tmp_path: Path) -> None:
    seed, fresh = tmp_path / "seed", tmp_path / "fresh"
    assert _hits_and_misses({"NUMBA_CACHE_DIR": str(seed)}) == [0, 1]  # compiled, written to the seed
    assert _hits_and_misses({"NUMBA_CACHE_DIR": str(fresh)}) == [0, 1]  # an empty cache compiles
    copied = tmp_path / "copied"
    assert _hits_and_misses({"NUMBA_CACHE_DIR": str(copied), "STEREO_RCNN_NUMBA_SEED": str(seed)}) == [1, 0]
    assert sorted(p.name for p in copied.rglob("*.nbi")) == sorted(p.name for p in seed.rglob("*.nbi"))
