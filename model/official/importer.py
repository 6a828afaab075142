"""The release's checkpoint (``stereo_rcnn_*_6477.pth``) -> a checkpoint of this project.

The release saved ``{'epoch', 'model', 'optimizer', 'uncert'}`` with ``torch.save`` under
PyTorch 0.3/0.4 and Python 2: the legacy (non-zip) format, Python 2 strings (read as latin1),
BatchNorm without ``num_batches_tracked``. Its ``model`` state_dict maps key for key onto
:class:`model.official.network.OfficialStereoRCNN` (same module names, same tensor layouts: the
release's channel orders are handled in the forward pass). A missing, extra or mis-shaped key
is refused with a one-line :class:`OfficialImportError` naming it: a file that loads must be the
network these presets describe, never a near miss that loads and computes garbage.
"""

from __future__ import annotations

import hashlib
import pickle
import warnings
from pathlib import Path

import torch

from model.checkpoint import write_checkpoint
from model.config import StereoRCNNConfig, config_to_dict, get_preset
from model.official.network import OfficialStereoRCNN


class OfficialImportError(ValueError):
    """A file that is not (exactly) the released network."""


def expected_shapes(cfg: StereoRCNNConfig) -> dict[str, tuple[int, ...]]:
    """Key -> shape of the state_dict the ``official`` architecture of ``cfg`` loads (no memory:
    built on the meta device)."""
    with torch.device("meta"):
        model = OfficialStereoRCNN(cfg)
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


def read_release_file(path: str | Path, *, unsafe_pickle: bool = False) -> dict:
    """The unpickled release file (a dict). Tensors only unless ``unsafe_pickle`` (arbitrary code
    in the pickle then runs: only for files you trust)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--checkpoint {path}: no such file")
    with open(path, "rb") as f:
        head = f.read(2)
    # the legacy format is a pickle (protocol opcode 0x80), the current one a zip archive
    if head[:1] != b"\x80" and head != b"PK":
        raise OfficialImportError(f"{path}: cannot read as a PyTorch checkpoint (neither a pickle nor a zip archive)")
    try:
        with warnings.catch_warnings():
            # torch warns that pickle arguments are ignored with weights_only; the legacy
            # (PyTorch 0.3/0.4) reader does pass the encoding on
            warnings.simplefilter("ignore", UserWarning)
            obj = torch.load(path, map_location="cpu", encoding="latin1", weights_only=not unsafe_pickle)
    except pickle.UnpicklingError as exc:
        text = str(exc)
        if "Unsupported global" in text or "GLOBAL" in text:
            found = next((line.strip() for line in text.splitlines() if "Unsupported global" in line), "a global")
            raise OfficialImportError(
                f"{path}: holds objects other than tensors ({found[:160]}); rerun with --unsafe-pickle only if you "
                "trust the file") from None
        raise OfficialImportError(f"{path}: cannot read as a PyTorch checkpoint ({_first_line(text)})") from None
    except Exception as exc:  # noqa: BLE001 - any unreadable file is bad input
        raise OfficialImportError(f"{path}: cannot read as a PyTorch checkpoint ({_first_line(str(exc))})") from None
    if not isinstance(obj, dict):
        raise OfficialImportError(f"{path}: expected a dict, found {type(obj).__name__}")
    return obj


def release_state_dict(obj: dict) -> dict[str, torch.Tensor]:
    """The network weights of an unpickled release file (its ``model`` entry, or the dict itself
    when it is a bare state_dict), keys as str, a DataParallel ``module.`` prefix removed and
    ``num_batches_tracked`` (written by PyTorch >= 0.4.1, unused in eval) dropped."""
    state = obj.get("model", obj) if isinstance(obj.get("model", None), dict) else obj
    out: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        name = key.decode("latin1") if isinstance(key, bytes) else str(key)
        if name.endswith("num_batches_tracked"):
            continue
        if not isinstance(value, torch.Tensor):
            raise OfficialImportError(f"key {name!r}: not a tensor ({type(value).__name__})")
        out[name] = value
    if out and all(k.startswith("module.") for k in out):
        out = {k[len("module."):]: v for k, v in out.items()}
    return out


def map_state_dict(state: dict[str, torch.Tensor], cfg: StereoRCNNConfig) -> dict[str, torch.Tensor]:
    """Check ``state`` against the architecture of ``cfg`` key by key and shape by shape; returns
    float32 contiguous copies. Raises :class:`OfficialImportError` at the first problem, naming
    the key (missing keys first, then extra ones, then shapes; the message counts the rest)."""
    expected = expected_shapes(cfg)
    missing = [k for k in expected if k not in state]
    extra = sorted(k for k in state if k not in expected)
    shapes = [k for k in expected if k in state and tuple(state[k].shape) != expected[k]]
    if missing:
        raise OfficialImportError(f"missing key {missing[0]!r} (expected shape {list(expected[missing[0]])})"
                                  + _more(len(missing) - 1, "missing"))
    if extra:
        raise OfficialImportError(f"extra key {extra[0]!r} (shape {list(state[extra[0]].shape)}): "
                                  f"not part of the {cfg.name} network" + _more(len(extra) - 1, "extra"))
    if shapes:
        k = shapes[0]
        raise OfficialImportError(f"key {k!r} has shape {list(state[k].shape)}, expected {list(expected[k])}"
                                  + _more(len(shapes) - 1, "mis-shaped"))
    out = {}
    for k in expected:
        t = state[k]
        if not t.is_floating_point():
            raise OfficialImportError(f"key {k!r}: dtype {t.dtype}, expected floating point")
        out[k] = t.detach().to(torch.float32).contiguous().clone()
    return out


# the layers whose outputs are logits or deltas: small random weights, as the release initialises them
_OUTPUT_LAYERS = ("RCNN_rpn.RPN_cls_score", "RCNN_rpn.RPN_bbox_pred_left_right", "RCNN_cls_score",
                  "RCNN_bbox_pred", "RCNN_dim_orien_pred", "kpts_class")


def random_release_state(shapes: dict[str, tuple[int, ...]], seed: int = 0) -> dict[str, torch.Tensor]:
    """Random weights for a release-layout key -> shape dict (tests and benchmarks: no copy of the
    released file is at hand). BatchNorm statistics are random too; scales keep the activations
    of the 33 residual blocks of order 1, and the output layers small so that scores do not
    saturate (saturated, tied scores have no defined order)."""
    g = torch.Generator().manual_seed(seed)
    norms = {k[: -len(".running_mean")] for k in shapes if k.endswith(".running_mean")}
    state = {}
    for key, shape in shapes.items():
        if key.endswith("num_batches_tracked"):
            continue
        prefix, leaf = key.rsplit(".", 1)
        if prefix in norms:
            t = {"weight": lambda: torch.rand(shape, generator=g) * 0.5 + 0.25,
                 "bias": lambda: torch.randn(shape, generator=g) * 0.05,
                 "running_mean": lambda: torch.randn(shape, generator=g) * 0.1,
                 "running_var": lambda: torch.rand(shape, generator=g) + 0.5}[leaf]()
        elif len(shape) >= 2:
            fan_in = shape[1] * (int(torch.tensor(shape[2:]).prod()) if len(shape) > 2 else 1)
            t = torch.randn(shape, generator=g) / fan_in ** 0.5
            if prefix in _OUTPUT_LAYERS:
                t = t * 0.1
        else:
            t = torch.randn(shape, generator=g) * 0.05
        state[key] = t
    return state


def _first_line(text: str) -> str:
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    return (lines[0] if lines else "unknown error")[:200]


def _more(count: int, what: str) -> str:
    return f" (and {count} more {what})" if count > 0 else ""


def import_official(checkpoint: str | Path, out: str | Path, *, preset: str = "official",
                    unsafe_pickle: bool = False) -> dict:
    """Read the release file, check and map it, write a checkpoint that ``predict --checkpoint``,
    ``export`` and (after export) ``serve`` use. Returns ``{"out", "keys", "parameters", "sha256"}``."""
    cfg = get_preset(preset)
    if cfg.architecture != "official":
        raise OfficialImportError(f"--preset {preset}: not an official-architecture preset (official, official-tiny)")
    out = Path(out)
    if out.is_dir():
        raise OfficialImportError(f"--out {out}: is a directory; give a file name such as official.pt")
    obj = read_release_file(checkpoint, unsafe_pickle=unsafe_pickle)
    state = map_state_dict(release_state_dict(obj), cfg)
    digest = _sha256(Path(checkpoint))
    epoch = obj.get("epoch")
    ckpt = {
        "model": state, "config": config_to_dict(cfg), "optimizer": None,
        "epoch": int(epoch) if isinstance(epoch, int) else None, "step": None, "uncertainty": {}, "metrics": {},
        "source": {"format": "HKUST-Aerial-Robotics/Stereo-RCNN release", "file": Path(checkpoint).name,
                   "sha256": digest},
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    write_checkpoint(out, ckpt)
    return {"out": str(out), "keys": len(state), "parameters": int(sum(t.numel() for t in state.values())),
            "sha256": digest}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


__all__ = ["OfficialImportError", "expected_shapes", "random_release_state", "read_release_file", "release_state_dict", "map_state_dict",
           "import_official"]
