"""OpenVINO on CPU (the optional ``openvino`` extra): bf16 where the CPU has it, fp32 elsewhere.

``openvino`` reads the same ONNX file as onnxruntime (OpenVINO's ONNX frontend, no conversion
step) and compiles it with ``INFERENCE_PRECISION_HINT`` bf16 when the CPU reports BF16 among its
optimisation capabilities (AVX-512 BF16 / AMX), f32 otherwise; ``openvino-fp32`` forces f32 (the
same runtime at the reference precision, for comparisons).

``openvino`` runs the whole network in bf16. ``openvino-mixed`` keeps the heads in fp32: the
graph is split where the first RoI pooling's outputs are read (:func:`split_at_heads`), the body
(backbone, FPN, RPN, RoI pooling) compiles in bf16 and the heads (box, dimension, orientation and
keypoint heads, their decoding, the last NMS) in f32, and one inference runs both in turn.
Splitting is the only way: OpenVINO 2026.4's CPU plugin ignores the per-node
``disable_fp16_compression`` runtime info under a bf16 hint (its runtime model still ran the
marked RoIAlign and FullyConnected nodes in bf16, with bit-identical outputs). The accuracy of
each is gated like any other precision (``stereo-rcnn gate-backends``, docs/SERVICE.md "Backends").

An ``InferRequest`` serves one inference at a time, so each compile keeps a pool of them: a call
takes an idle one or creates one, and gives it back afterwards (concurrent calls are safe). Each
input shape gets a compile with that shape fixed (:class:`OpenVinoBackend`).
"""

from __future__ import annotations

import logging
import queue
import threading
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from service.inference.backends.base import BackendInfo, BackendOptions, BackendUnavailable, ModelError

log = logging.getLogger("service")


def _import_openvino():
    try:
        import openvino as ov
    except ImportError:
        raise BackendUnavailable("backend openvino needs the openvino package: "
                                 "pip install 'stereo-rcnn[openvino]'") from None
    return ov


_FLOAT_TYPES = {"f32", "f16", "bf16"}


def split_at_heads(model, start_types: tuple[str, ...] = ("ROIAlign",)):
    """(body, heads, names of the heads' inputs) of an OpenVINO model, cut below ``start_types``.

    The heads are every node downstream of a RoI pooling node (not the pooling itself), plus the
    shape computations they read (integer subgraphs ending at ``ShapeOf``, which the heads
    recompute so that their shapes stay as well known as in the whole graph; cutting them would
    turn known sizes into unknown data). Every other edge into the heads becomes a parameter of
    the heads model and a result of the body model, named ``<node>:<port>``.
    """
    ov = _import_openvino()
    ops = model.get_ordered_ops()
    heads: set[str] = set()
    stack = [t.get_node() for op in ops if op.get_type_name() in start_types
             for out in op.outputs() for t in out.get_target_inputs()]
    while stack:
        op = stack.pop()
        if op.get_friendly_name() not in heads:
            heads.add(op.get_friendly_name())
            stack.extend(t.get_node() for out in op.outputs() for t in out.get_target_inputs())
    memo: dict[str, bool] = {}

    def shape_only(src) -> bool:  # an integer value computed from shapes and constants only
        node = src.get_node()
        key = node.get_friendly_name()
        if key not in memo:
            kind = node.get_type_name()
            if kind in ("Constant", "Parameter", "ShapeOf"):
                memo[key] = True
            elif src.get_element_type().get_type_name() in _FLOAT_TYPES:
                memo[key] = False
            else:
                memo[key] = all(shape_only(i.get_source_output()) for i in node.inputs())
        return memo[key]

    def absorb(src) -> None:
        node = src.get_node()
        if node.get_friendly_name() in heads or node.get_type_name() in ("Constant", "Parameter"):
            return
        heads.add(node.get_friendly_name())
        if node.get_type_name() != "ShapeOf":
            for i in node.inputs():
                absorb(i.get_source_output())

    for op in [op for op in ops if op.get_friendly_name() in heads]:
        for inp in op.inputs():
            src = inp.get_source_output()
            if (src.get_node().get_friendly_name() not in heads
                    and src.get_element_type().get_type_name() not in _FLOAT_TYPES and shape_only(src)):
                absorb(src)
    heads.update(r.get_friendly_name() for r in model.get_results())
    params: dict[str, object] = {}
    crossing, rewire = [], []
    for op in ops:
        if op.get_friendly_name() not in heads:
            continue
        for inp in op.inputs():
            src = inp.get_source_output()
            node = src.get_node()
            if node.get_friendly_name() in heads or node.get_type_name() == "Constant":
                continue
            key = f"{node.get_friendly_name()}:{src.get_index()}"
            if key not in params:
                param = ov.opset13.parameter(src.get_partial_shape(), src.get_element_type(), name=key)
                param.output(0).get_tensor().set_names({key})
                params[key] = param
                crossing.append(src)
            rewire.append((inp, params[key]))
    # the body's results hold the crossing outputs before the heads are rewired off them
    body = ov.Model([ov.opset13.result(src) for src in crossing], model.get_parameters(), "body")
    for inp, param in rewire:
        inp.replace_source_output(param.output(0))
    head = ov.Model(model.get_results(), list(params.values()), "heads")
    return body, head, list(params)


@contextmanager
def _pooled_request(pool: queue.SimpleQueue, compiled):
    """An idle infer request of ``compiled`` from ``pool`` (a new one if none), given back after."""
    try:
        request = pool.get_nowait()
    except queue.Empty:
        request = compiled.create_infer_request()
    try:
        yield request
    finally:
        pool.put(request)


def _infer(request, feeds: dict[str, np.ndarray], index: dict[str, int], outputs: list[str]) -> list[np.ndarray]:
    """One inference; the named outputs as arrays of their own.

    The inputs are shared, not copied into the request's tensors: they are C-contiguous float32
    arrays that nothing writes while the request runs. The outputs are copied out of the request
    (``share_outputs`` off), since its buffers are reused by its next inference."""
    values = request.infer(feeds, share_inputs=True, share_outputs=False).to_tuple()
    return [values[index[name]] for name in outputs]


def _precision_label(hint) -> str:
    """OpenVINO's element type (``<Type: 'bfloat16'>``, ``f32``) as this project writes it."""
    text = str(hint).lower()
    for token, label in (("bf16", "bf16"), ("bfloat16", "bf16"), ("f32", "fp32"), ("float32", "fp32"),
                         ("f16", "fp16"), ("float16", "fp16")):
        if token in text:
            return label
    return text


class _Compiled:
    """One compiled network and a pool of its infer requests."""

    def __init__(self, compiled) -> None:
        self.compiled = compiled
        self.input_names = [i.get_any_name() for i in compiled.inputs]
        self.output_names = [o.get_any_name() for o in compiled.outputs]
        self._index = {name: k for k, name in enumerate(self.output_names)}
        self._requests: queue.SimpleQueue = queue.SimpleQueue()

    def precision(self) -> str:
        return _precision_label(self.compiled.get_property("INFERENCE_PRECISION_HINT"))

    def run(self, feeds: dict[str, np.ndarray], outputs: list[str]) -> list[np.ndarray]:
        with _pooled_request(self._requests, self.compiled) as request:
            return _infer(request, feeds, self._index, outputs)


class _Split:
    """A bf16 body and fp32 heads (:func:`split_at_heads`), run in turn as one network."""

    def __init__(self, body: _Compiled, heads: _Compiled, keys: list[str]) -> None:
        self.body, self.heads, self._keys = body, heads, keys
        self.input_names, self.output_names = body.input_names, heads.output_names

    def precision(self) -> str:
        return "bf16+fp32"

    def run(self, feeds: dict[str, np.ndarray], outputs: list[str]) -> list[np.ndarray]:
        # the body's outputs are copies (share_outputs off), so the heads may share them
        mid = dict(zip(self._keys, self.body.run(feeds, self.body.output_names)))
        return self.heads.run(mid, outputs)


class OpenVinoBackend:
    """The ONNX file compiled by OpenVINO for the CPU device, with a pool of infer requests per compile.

    The graph's inputs have dynamic height and width. Besides the dynamic compile, each input
    shape seen gets a compile of its own with that shape fixed (the first ``options.static_shapes``
    shapes; later new shapes run on the dynamic one): OpenVINO then plans the backbone's kernels
    and memory once, and the network takes about a sixth less CPU (docs/BENCHMARKS.md), for about
    100 MB of resident memory per shape (lite; its own weights and buffers). The first
    request of a new shape waits for its compile (seconds); a shape's compile never changes for
    the life of the process, so one pair always gets the same answer.
    """

    name = "openvino"
    force_fp32 = False

    def __init__(self, path: Path, data: bytes, options: BackendOptions, metadata: dict[str, str]) -> None:
        ov = _import_openvino()
        self._core = ov.Core()
        self._path = path
        try:
            model = self._core.read_model(str(path))
        except Exception as exc:  # OpenVINO raises RuntimeError subclasses of its own
            raise ModelError(f"{path}: OpenVINO cannot read it: {str(exc).splitlines()[0]}") from None
        capabilities = self._core.get_property("CPU", "OPTIMIZATION_CAPABILITIES")
        bf16 = not self.force_fp32 and "BF16" in capabilities
        self._config = {"INFERENCE_PRECISION_HINT": "bf16" if bf16 else "f32",
                        "INFERENCE_NUM_THREADS": options.intra_op_threads,
                        "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY"}
        try:
            self._dynamic = self._build(model)
        except Exception as exc:
            raise ModelError(f"{path}: OpenVINO cannot compile it: {str(exc).splitlines()[0]}") from None
        self.input_names = self._dynamic.input_names
        self.output_names = self._dynamic.output_names
        self.metadata = metadata
        self._static: dict[tuple, _Compiled | _Split | None] = {}
        self._max_static = options.static_shapes
        self._lock = threading.Lock()
        self.info = BackendInfo(self.name, self._dynamic.precision(), f"openvino {ov.__version__.split('-')[0]}",
                                str(path), {"device": "CPU", "threads": options.intra_op_threads,
                                            "static_shapes": options.static_shapes,
                                            "cpu_capabilities": list(capabilities)})

    def _build(self, model) -> _Compiled | _Split:
        return _Compiled(self._core.compile_model(model, "CPU", self._config))

    def _network_for(self, feeds: dict[str, np.ndarray]) -> _Compiled | _Split:
        key = tuple(sorted((name, tuple(value.shape)) for name, value in feeds.items()))
        net = self._static.get(key)
        if net is not None:
            return net
        with self._lock:  # one compile at a time; a request of a known shape does not wait here
            if key not in self._static:
                if len(self._static) >= self._max_static:
                    return self._dynamic
                self._static[key] = self._compile_static(dict(key))
            return self._static[key] or self._dynamic

    def _compile_static(self, shapes: dict[str, tuple]) -> _Compiled | _Split | None:
        try:
            model = self._core.read_model(str(self._path))
            model.reshape({name: list(shape) for name, shape in shapes.items()})
            return self._build(model)
        except Exception as exc:  # a shape the graph cannot be specialised to runs dynamic, as before
            log.warning("openvino: no static compile for %s (%s); using the dynamic one", shapes,
                        str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
            return None

    def run(self, feeds: dict[str, np.ndarray], outputs: list[str]) -> list[np.ndarray]:
        return self._network_for(feeds).run(feeds, outputs)


class OpenVinoMixedBackend(OpenVinoBackend):
    """bf16 up to the RoI pooling, fp32 heads: two compiled models run in turn (f32 everywhere
    when the CPU has no bf16)."""

    name = "openvino-mixed"

    def _build(self, model) -> _Compiled | _Split:
        if self._config["INFERENCE_PRECISION_HINT"] != "bf16":
            return super()._build(model)
        body, heads, keys = split_at_heads(model)
        return _Split(_Compiled(self._core.compile_model(body, "CPU", self._config)),
                      _Compiled(self._core.compile_model(heads, "CPU", {**self._config,
                                                                         "INFERENCE_PRECISION_HINT": "f32"})), keys)


class OpenVinoFp32Backend(OpenVinoBackend):
    """OpenVINO forced to f32 (the reference precision on the same runtime)."""

    name = "openvino-fp32"
    force_fp32 = True


OPENVINO_BACKENDS = {cls.name: cls for cls in (OpenVinoBackend, OpenVinoMixedBackend, OpenVinoFp32Backend)}
