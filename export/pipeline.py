"""One ``stereo-rcnn export`` run: the float32 graph, optionally its int8 graph, optionally the
parity check, and the record of all three.

With ``quantize="int8"`` the int8 graph is written to ``out`` and the float32 graph beside it as
``<stem>.fp32.onnx`` (export/quantize.py); otherwise ``out`` is the float32 graph. The check
(export/parity.py) decides :attr:`ExportResult.ok` on the float32 graph alone; the int8 graph's
agreement with PyTorch is recorded for information (quantisation moves scores by design).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from export.onnx_export import export_checkpoint
from export.parity import (PairResult, ParityReport, check_parity, compare_detections, default_check_pairs,
                           make_session, run_onnx, run_torch)


@dataclass
class ExportResult:
    """What an export run wrote and found. ``record`` is the JSON ``export --json`` writes:
    ``fp32`` ({"path", "seconds", "bytes"}), ``preset``, optionally ``box_silhouette``, ``int8``
    (export/quantize.py's record), ``check`` and ``check_int8``."""

    record: dict
    fp32_path: Path
    parity: ParityReport | None = None
    int8_parity: list[PairResult] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """False only when the check ran and the float32 graph differs from PyTorch."""
        return self.parity is None or self.parity.ok


def run_export_pipeline(checkpoint: str | Path, out: str | Path, *, quantize: str | None = None,
                        calibration_data: str | Path | None = None, calibration_count: int = 32,
                        calibration_split: str | None = None, silhouette_data: str | Path | None = None,
                        silhouette_split: str = "train", check: bool = False, name: str | None = None,
                        version: str | None = None, threads: int | None = None) -> ExportResult:
    """Export ``checkpoint`` (a ``train`` checkpoint) to ``out``, then quantise and check as asked.

    ``threads``: torch's CPU threads (left as they are when None) and onnxruntime's (1 when None).
    A tqdm bar shows the steps.
    """
    out = Path(out)
    if threads is not None:
        torch.set_num_threads(threads)
    ort_threads = threads or 1
    fp32_out = out.with_name(out.stem + ".fp32.onnx") if quantize else out
    steps = 1 + bool(quantize) + bool(check)
    record: dict = {}
    result = ExportResult(record, fp32_out)
    with tqdm(total=steps, desc="export", unit="step") as bar:
        bar.set_postfix_str("torch.export + ONNX conversion")
        exported, model, cfg = export_checkpoint(checkpoint, fp32_out, name=name, version=version,
                                                silhouette_data=silhouette_data, silhouette_split=silhouette_split)
        record["fp32"] = {k: exported[k] for k in ("path", "seconds", "bytes")}
        if "box_silhouette" in exported:
            record["box_silhouette"] = exported["box_silhouette"]
        record["preset"] = cfg.name
        bar.update(1)
        if quantize:
            from export.quantize import calibration_pairs, quantize_int8

            bar.set_postfix_str("int8 calibration")
            calib = calibration_pairs(calibration_data, cfg, calibration_count, calibration_split)
            record["int8"] = quantize_int8(fp32_out, out, calib)
            bar.update(1)
        if check:
            bar.set_postfix_str("parity check")
            pairs = default_check_pairs(cfg)
            result.parity = check_parity(model, str(fp32_out), pairs, threads=ort_threads)
            record["check"] = result.parity.as_dict()
            if quantize:
                session = make_session(out, ort_threads)
                result.int8_parity = [
                    compare_detections(pair_name, run_torch(model, left, right), run_onnx(session, left, right),
                                       int(left.shape[2]), int(left.shape[3]))
                    for pair_name, left, right in pairs]
                record["check_int8"] = [r.as_dict() for r in result.int8_parity]
            bar.update(1)
    return result


__all__ = ["ExportResult", "run_export_pipeline"]
