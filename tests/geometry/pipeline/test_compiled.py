"""The compiled kernels (geometry/pipeline/compiled.py): a shipped cache folder
(``STEREO_RCNN_NUMBA_SEED``) spares a fresh process the compilation, as in the serving image, and
nothing is compiled before a pipeline needs it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tests.support import REPO

PROBE = ("import json, geometry.pipeline.match_kernels as m; s = m.ssd_sums.dispatcher.stats; "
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


def test_importing_the_commands_compiles_nothing() -> None:
    # `stereo-rcnn evaluate --help` on a fresh install: no kernel compiled until a pipeline needs one
    probe = ("import importlib, json, stereo_rcnn.cli as cli, geometry.pipeline.compiled as c\n"
             "for name, (module, _) in cli.SUBCOMMANDS.items():\n"
             "    if name not in ('train', 'ray-serve'): importlib.import_module(module)\n"
             "import geometry.pipeline.objects3d\n"
             "print(json.dumps([len(c._KERNELS), sum(k.compiled for k in c._KERNELS)]))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300, check=True,
                         cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    n, compiled = json.loads(out.stdout.strip().splitlines()[-1])
    assert n >= 8 and compiled == 0


def test_compile_all_compiles_every_kernel() -> None:
    from geometry.pipeline import compiled

    compiled.compile_all()
    assert len(compiled._KERNELS) >= 8 and all(k.compiled for k in compiled._KERNELS)


def test_the_cache_name_follows_the_compile_options() -> None:
    from geometry.pipeline.compiled import cache_name

    base = cache_name("ssd_sums", {"cache": True, "nogil": True, "fastmath": {"reassoc", "nsz"}})
    assert base == cache_name("ssd_sums", {"fastmath": {"nsz", "reassoc"}, "nogil": True, "cache": True})
    assert base != cache_name("ssd_sums", {"cache": True, "nogil": False, "fastmath": {"reassoc", "nsz"}})
    assert base != cache_name("ssd_sums", {"cache": True, "nogil": True})
