"""export.from_onnx and scripts/checkpoint_from_onnx.py: an exported graph gives its weights back
(GroupNorm's folded affine parameters included), the rebuilt model reproduces the graph, and what
does not fit is refused in one line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import numpy_helper

from export.from_onnx import RebuildError, checkpoint_from_onnx
from model.checkpoint import load_checkpoint
from tests.support import REPO

SCRIPT = [sys.executable, str(REPO / "scripts" / "checkpoint_from_onnx.py")]


def test_the_graph_gives_back_every_weight_of_its_checkpoint(exported) -> None:
    rebuilt_model, rebuilt_cfg, rebuilt = checkpoint_from_onnx(exported["fp32"])
    model, cfg, ckpt = load_checkpoint(exported["checkpoint"])
    assert rebuilt_cfg == cfg and not rebuilt_model.training
    original = model.state_dict()
    assert rebuilt["model"].keys() == original.keys()
    norms = [k for k in original if ".bn" in k or "downsample.1" in k]
    assert norms  # the tiny backbone's GroupNorms: folded into Mul/Add by the exporter
    for name, value in original.items():
        torch.testing.assert_close(rebuilt["model"][name], value, rtol=0, atol=0, msg=name)
    assert rebuilt["step"] == ckpt["step"] and rebuilt["config"]["preset"] == "tiny"
    assert rebuilt["source"]["file"] == exported["fp32"].name and len(rebuilt["source"]["sha256"]) == 64


def test_the_script_checks_the_rebuilt_model_against_the_graph(exported, tmp_path: Path) -> None:
    out = tmp_path / "rebuilt.pt"
    done = subprocess.run(SCRIPT + [str(exported["fp32"]), str(out)], capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert "reproduces" in done.stdout and out.is_file()
    _, cfg, ckpt = load_checkpoint(out)
    assert ckpt["optimizer"] is None and cfg.name == "tiny"


def _without_a_norm_scale(src: Path, dst: Path) -> None:
    """The graph with one GroupNorm's Mul fed by a non-constant: its scale cannot be read back."""
    proto = onnx.load(str(src))
    mul = next(n for n in proto.graph.node if n.op_type == "Mul"
               and any(p.op_type == "Reshape" and p.output[0] in n.input for p in proto.graph.node
                       if any(q.op_type == "InstanceNormalization" and q.output[0] in p.input for q in proto.graph.node)))
    mul.input[1] = mul.input[0]
    onnx.save(proto, str(dst))


def test_graphs_that_do_not_fit_are_refused(exported, tmp_path: Path) -> None:
    broken = tmp_path / "broken.onnx"
    _without_a_norm_scale(exported["fp32"], broken)
    with pytest.raises(RebuildError, match="^after model.backbone"):
        checkpoint_from_onnx(broken)
    # a weight of the wrong shape
    proto = onnx.load(str(exported["fp32"]))
    init = next(t for t in proto.graph.initializer if t.name.endswith("conv1.weight"))
    init.CopyFrom(numpy_helper.from_array(np.zeros((1, 1, 1, 1), np.float32), init.name))
    onnx.save(proto, str(tmp_path / "shape.onnx"))
    with pytest.raises(RebuildError, match="shape"):
        checkpoint_from_onnx(tmp_path / "shape.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a graph")
    for src in (broken, tmp_path / "junk.onnx", tmp_path / "absent.onnx"):
        done = subprocess.run(SCRIPT + [str(src), str(tmp_path / "x.pt")], capture_output=True, text=True, cwd=REPO)
        assert done.returncode == 2 and done.stderr.count("\n") == 1 and "Traceback" not in done.stderr, done.stderr
        assert done.stderr.startswith("checkpoint_from_onnx: ") and not (tmp_path / "x.pt").exists()
