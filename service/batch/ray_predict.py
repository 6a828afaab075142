"""``stereo-rcnn predict --model M --data DIR --ray [--address A]``: the frames spread over a Ray cluster.

A pool of Ray actors, each with its own onnxruntime session (``--threads`` intra-op threads, one
Ray CPU per thread, as many actors as the cluster's CPUs allow), runs the very code of the local
run (:func:`service.batch.predict.frame_outputs`, written by the same
:func:`geometry.kitti.predictions.write_prediction`), so the files are the same. Only the driver touches
the file system: it reads each frame, ships the decoded images through Ray's object store, and writes
what comes back; the model travels as bytes (for the default backend; other backends open the same
path on every node). Worker nodes therefore need the package, not the data or the model. At most two frames per actor are in flight, so memory stays bounded on big splits.

Without ``--address`` a local cluster is started and stopped again; with it the run joins that
cluster and leaves it running.
"""

from __future__ import annotations

import tempfile
from collections.abc import Collection
from pathlib import Path
from typing import Any

from tqdm import tqdm

from geometry.kitti.dataset import KittiFolder, select_frames
from geometry.kitti.predictions import write_prediction
from geometry.kitti.records import DEFAULT_KITTI_SCORE
from service.batch.predict import frame_outputs
from service.ray_serve import connect

DEFAULT_THREADS = 1  # intra-op threads per actor: one single-threaded session per core is the fastest use
IN_FLIGHT_PER_ACTOR = 2  # one running, one waiting: the actor never idles on the driver's reads
LOCAL_OBJECT_STORE_BYTES = 512 * 1024 * 1024


class FrameWorker:
    """One actor: a session on the shipped model bytes (or on ``model_path``); ``run`` is :func:`frame_outputs`."""

    def __init__(self, model_path: str, model_bytes: bytes | None, backend: str, threads: int, align: bool,
                 score_threshold: float | None, test_time_flip: bool = False, kitti_score: str = DEFAULT_KITTI_SCORE) -> None:
        from service.inference.detector import Detector

        path = Path(model_path)
        if model_bytes is not None:
            # the Detector reads the model from a path (and hashes it): a private temporary copy
            self._dir = tempfile.TemporaryDirectory(prefix="stereo-rcnn-model-")
            path = Path(self._dir.name) / "model.onnx"
            path.write_bytes(model_bytes)
        self._detector = Detector(path, intra_op_threads=threads, backend=backend, test_time_flip=test_time_flip)
        self._align = align
        self._score_threshold = score_threshold
        self._kitti_score = kitti_score

    def run(self, frame_id: str, left, right, stereo) -> tuple[str, str, dict[str, Any], int]:
        kitti_text, document, n = frame_outputs(self._detector, left, right, stereo, align=self._align,
                                                score_threshold=self._score_threshold, kitti_score=self._kitti_score)
        return frame_id, kitti_text, document, n


def actor_count(cluster_cpus: float, threads: int, frames: int) -> int:
    """Actors that fit the cluster's CPUs at ``threads`` each, no more than there are frames."""
    n = int(cluster_cpus + 1e-9) // threads
    if n < 1:
        raise ValueError(f"--threads {threads} needs {threads} CPUs per actor, the Ray cluster has {cluster_cpus:g}")
    return min(n, frames)


def predict_folder_on_ray(model: str | Path, data: str | Path, out: str | Path, *, subset: str = "training",
                          split: str | Path | None = "val", limit: int | None = None, align: bool = True,
                          score_threshold: float | None = None, kitti_score: str = DEFAULT_KITTI_SCORE,
                          backend: str | None = None, threads: int | None = None, test_time_flip: bool = False,
                          address: str | None = None, skip: Collection[str] = ()) -> dict:
    """:func:`service.batch.predict.predict_folder` with the frames spread over the Ray cluster at
    ``address`` (None: a local one, started and stopped here); returns ``{"frames", "objects",
    "actors"}`` of the frames run (those in ``skip`` are not). ``threads`` None: 1 per actor."""
    folder = KittiFolder(data, subset)
    frame_ids = [f for f in select_frames(folder, split, limit) if f not in skip]
    model = Path(model)
    if not model.is_file():
        raise FileNotFoundError(f"model file not found: {model}")
    threads = threads or DEFAULT_THREADS
    from service.inference.backends import DEFAULT_BACKEND
    from service.inference.detector import Detector

    backend = backend or DEFAULT_BACKEND
    Detector(model, intra_op_threads=1, backend=backend)  # a model that cannot load fails here, as one line
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    import ray

    connect(address, LOCAL_OBJECT_STORE_BYTES)
    try:
        n_actors = actor_count(ray.cluster_resources().get("CPU", 0.0), threads, len(frame_ids))
        worker_cls = ray.remote(num_cpus=threads)(FrameWorker)
        # the default backend needs the .onnx file alone: it travels; other backends read files beside
        # it (an int8 sibling, a compiled cache), so their actors open the same path on their node
        model_ref = ray.put(model.read_bytes()) if backend == DEFAULT_BACKEND else None
        actors = [worker_cls.remote(str(model.resolve()), model_ref, backend, threads, align, score_threshold,
                                    test_time_flip, kitti_score)
                  for _ in range(n_actors)]
        n_objects = _drive(folder, frame_ids, actors, out)
    finally:
        ray.shutdown()  # a local cluster stops with it; a joined one is only disconnected from
    return {"frames": len(frame_ids), "objects": n_objects, "actors": n_actors}


def _drive(folder: KittiFolder, frame_ids: list[str], actors: list, out: Path) -> int:
    """Feed the actors frame by frame (bounded in-flight), write each result as it comes back."""
    import ray

    pending: dict = {}  # object ref -> (actor, frame id)
    todo = iter(frame_ids)
    free = [a for a in actors for _ in range(IN_FLIGHT_PER_ACTOR)]
    n_objects = 0
    with tqdm(total=len(frame_ids), desc="predict (ray)", unit="frame") as bar:
        while True:
            while free:
                frame_id = next(todo, None)
                if frame_id is None:
                    break
                actor = free.pop()
                ref = actor.run.remote(frame_id, folder.read_left(frame_id), folder.read_right(frame_id),
                                       folder.calib(frame_id).stereo)
                pending[ref] = (actor, frame_id)
            if not pending:
                return n_objects
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                actor, frame_id = pending.pop(ref)
                free.append(actor)
                try:
                    _, kitti_text, document, n = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:  # the frame's own error, as the local run has it
                    cause = exc.cause
                    if isinstance(cause, (ValueError, FileNotFoundError)):
                        raise ValueError(f"frame {frame_id}: {cause}") from None
                    raise
                write_prediction(out, frame_id, kitti_text, document)
                n_objects += n
                bar.update(1)
