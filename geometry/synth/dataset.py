"""Synthetic datasets on disk, in the layout of KITTI's object benchmark::

    OUT/training/{image_2,image_3}/NNNNNN.png, OUT/training/{label_2,calib}/NNNNNN.txt,
    OUT/ImageSets/{train,val}.txt, OUT/synth.json (seed, count, settings, statistics)

Frame ``i`` of seed ``s`` is drawn from ``np.random.default_rng([s, i])``: it does not depend
on ``count`` nor on the number of worker processes, and the same seed gives identical bytes.
"""

from __future__ import annotations

import itertools
import json
import multiprocessing
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from contextlib import ExitStack
from dataclasses import asdict, replace
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from geometry.kitti.labels import KittiObject, read_labels, write_labels
from geometry.synth.render import Frame, render_frame
from geometry.synth.rig import RigRange
from geometry.synth.scenes import sample_scene
from geometry.synth.settings import SynthError, SynthSettings

FORMAT_VERSION = 2  # 2: car-shaped, specular bodies (1: two matte boxes per object)
_SUBDIRS = ("image_2", "image_3", "label_2", "calib")


def split_ids(count: int, seed: int, val_fraction: float) -> tuple[list[str], list[str]]:
    """Deterministic train/val split of frame ids ``000000..`` (both non-empty when possible)."""
    n_val = int(round(count * val_fraction))
    if count >= 2 and 0.0 < val_fraction < 1.0:
        n_val = min(max(n_val, 1), count - 1)
    perm = np.random.default_rng([seed, 0x5E11]).permutation(count)
    val = set(perm[:n_val].tolist())
    ids = [f"{i:06d}" for i in range(count)]
    return [f for i, f in enumerate(ids) if i not in val], [f for i, f in enumerate(ids) if i in val]


def _prepare_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise SynthError(f"{out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise SynthError(f"{out} is not empty (pass overwrite=True / --overwrite to replace a synth dataset)")
        if not (out / "synth.json").is_file():
            raise SynthError(f"{out} is not empty and holds no synth.json: refusing to overwrite it")
        for sub in ("training", "ImageSets"):
            if (out / sub).is_dir():
                shutil.rmtree(out / sub)
        (out / "synth.json").unlink()
    for sub in _SUBDIRS:
        (out / "training" / sub).mkdir(parents=True, exist_ok=True)
    (out / "ImageSets").mkdir(parents=True, exist_ok=True)


def _replace_with(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_frame(root: str | Path, frame_id: str, frame: Frame, png_compression: int = 1) -> None:
    """Write one frame's four files under ``root/training``, each atomically, the calib file last: a
    frame whose calib file exists is whole (what ``resume`` relies on)."""
    t = Path(root) / "training"
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)]
    for sub, img in (("image_2", frame.left), ("image_3", frame.right)):
        ok, png = cv2.imencode(".png", np.ascontiguousarray(img[:, :, ::-1]), params)
        if not ok:
            raise SynthError(f"cannot encode {t / sub / frame_id}.png")
        _replace_with(t / sub / f"{frame_id}.png", png.tobytes())
    labels = t / "label_2" / f"{frame_id}.txt"
    write_labels(labels.with_name(labels.name + ".tmp"), frame.labels)
    os.replace(labels.with_name(labels.name + ".tmp"), labels)
    _replace_with(t / "calib" / f"{frame_id}.txt", frame.calib.to_text().encode())


def _frame_from_disk(out: Path, seed: int, index: int, settings: SynthSettings, rigs: RigRange | None
                     ) -> tuple[list[KittiObject], int, bool]:
    """What :func:`_render_and_write` returns, for a frame an interrupted run wrote: its labels from
    its file, its scene drawn again (cheap, without rendering) for the rest."""
    scene = sample_scene(np.random.default_rng([seed, index]), frame_settings(settings, rigs, seed, index))
    labels = read_labels(out / "training" / "label_2" / f"{index:06d}.txt")
    return labels, scene.num_objects, bool(scene.right_gain != 1.0)


def frame_settings(settings: SynthSettings, rigs: RigRange | None, seed: int, index: int) -> SynthSettings:
    """The settings of frame ``index``: ``settings`` with the rig and camera height ``rigs`` draws for it."""
    if rigs is None:
        return settings
    rig, camera_height = rigs.draw(seed, index)
    return replace(settings, rig=rig, camera_height_m=camera_height)


def _render_and_write(out: Path, seed: int, index: int, settings: SynthSettings, rigs: RigRange | None
                      ) -> tuple[list[KittiObject], int, bool]:
    """Frame ``index`` of the dataset ``seed``, rendered from its own generator and written:
    (its labels, its number of objects, whether the right image's brightness differs)."""
    frame = render_frame(np.random.default_rng([seed, index]), frame_settings(settings, rigs, seed, index))
    write_frame(out, f"{index:06d}", frame, settings.png_compression)
    return frame.labels, frame.scene.num_objects, bool(frame.scene.right_gain != 1.0)


def _settings_record(settings: SynthSettings) -> dict:
    """``settings`` as ``synth.json`` holds them; KITTI's rig (None) is left out, as before rigs existed."""
    record = asdict(settings)
    if record["rig"] is None:
        del record["rig"]
    return record


def _resumable(out: Path, record: dict) -> set[int]:
    """The frames of an interrupted render in ``out`` that are whole (their calib file, written last,
    exists); :class:`SynthError` unless ``out`` holds an unfinished render of the same arguments."""
    try:
        before = json.loads((out / "synth.json").read_text())
    except (OSError, ValueError):
        raise SynthError(f"--resume: {out} holds no readable synth.json: nothing to resume") from None
    now = json.loads(json.dumps(record))  # as the file holds it (tuples become lists)
    differ = [k for k in sorted(set(now) | set(before)) if k not in ("complete", "stats") and before.get(k) != now.get(k)]
    if differ:
        raise SynthError(f"--resume: {out} was rendered with other arguments ({', '.join(differ)} differ); "
                         "use the same flags, or --overwrite")
    for sub in _SUBDIRS:
        (out / "training" / sub).mkdir(parents=True, exist_ok=True)
    (out / "ImageSets").mkdir(parents=True, exist_ok=True)
    calib = out / "training" / "calib"
    return {int(p.stem) for p in calib.glob("*.txt") if p.stem.isdigit() and int(p.stem) < record["count"]}


def generate_dataset(out: str | Path, count: int, seed: int = 0, val_fraction: float = 0.5,
                     progress: bool = True, settings: SynthSettings | None = None,
                     overwrite: bool = False, workers: int = 1, rigs: RigRange | None = None,
                     resume: bool = False) -> dict:
    """Render ``count`` frames into ``out`` (KITTI layout) and return the ``synth.json`` record.

    ``rigs``: a rig drawn per frame (:class:`geometry.synth.rig.RigRange`; its camera heights
    replace ``settings.camera_height_m``); None renders every frame with ``settings.rig``.

    ``workers`` > 1 renders in that many processes (at most one per usable CPU and frame): frame i
    depends on (seed, i) alone, so the files are the same bytes whatever the number of workers.
    Raises :class:`SynthError` for a bad count/fraction/workers or a non-empty folder (unless
    ``overwrite`` and it is a synth dataset). ``resume`` continues an interrupted render of the same
    arguments in ``out`` (frames whose files are whole are kept; :class:`SynthError` if ``out``
    holds another dataset): the files are then those of an uninterrupted run.
    """
    from tqdm import tqdm

    settings = settings or SynthSettings()
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise SynthError(f"count must be a positive integer, got {count!r}")
    if not (0.0 <= float(val_fraction) <= 1.0):
        raise SynthError(f"val_fraction must be in [0, 1], got {val_fraction}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SynthError(f"seed must be a non-negative integer, got {seed!r}")
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise SynthError(f"workers must be a positive integer, got {workers!r}")
    out = Path(out)
    if not resume:
        _prepare_out(out, overwrite)
    train, val = split_ids(int(count), int(seed), float(val_fraction))
    record = {"generator": "stereo-rcnn synth", "format_version": FORMAT_VERSION, "seed": int(seed),
              "count": int(count), "val_fraction": float(val_fraction), "settings": _settings_record(settings),
              "image_size": None if rigs else [settings.width, settings.height], "train": len(train),
              "val": len(val), "complete": False}
    if rigs is not None:
        record["rigs"] = rigs.record()
    done: set[int] = set()
    if resume:
        done = _resumable(out, record)
    # written first, so that an interrupted run is still recognised (resumed, or replaced by --overwrite)
    (out / "synth.json").write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    stats = {"Car": 0, "Van": 0, "DontCare": 0, "objects": 0, "frames_with_brightness_diff": 0,
             "truncated_labels": 0, "occluded_labels": 0}
    indices = [i for i in range(int(count)) if i not in done]
    render = partial(_render_and_write, out, int(seed), settings=settings, rigs=rigs)
    kept = (_frame_from_disk(out, int(seed), i, settings, rigs) for i in sorted(done))
    with ExitStack() as stack:
        if workers > 1:
            # no more processes than frames or usable CPUs (each holds a renderer's buffers); spawn,
            # not fork: the caller may hold threads (torch, OpenCV) that a fork would copy
            processes = min(int(workers), len(indices), len(os.sched_getaffinity(0)))
            spawn = multiprocessing.get_context("spawn")
            pool = stack.enter_context(ProcessPoolExecutor(processes, mp_context=spawn))
            results = pool.map(render, indices, chunksize=4)
        else:
            results = map(render, indices)
        rendered = tqdm(results, total=len(indices), desc="synth", unit="frame", disable=not progress)
        for labels, num_objects, brightness_diff in itertools.chain(kept, rendered):
            stats["objects"] += num_objects
            stats["frames_with_brightness_diff"] += int(brightness_diff)
            for lab in labels:
                stats[lab.type] += 1
                if lab.type != "DontCare":
                    stats["truncated_labels"] += int(lab.truncated > 0)
                    stats["occluded_labels"] += int(lab.occluded > 0)
    (out / "ImageSets" / "train.txt").write_text("".join(f + "\n" for f in train))
    (out / "ImageSets" / "val.txt").write_text("".join(f + "\n" for f in val))
    record.update(complete=True, stats=stats)
    (out / "synth.json").write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    return record
