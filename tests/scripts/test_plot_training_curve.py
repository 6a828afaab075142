"""scripts/plot_training_curve.py reads a resumed run's log.jsonl (train, val and resume lines)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from tests.support import REPO



def test_a_resume_line_is_neither_a_loss_nor_a_validation(tmp_path) -> None:
    metrics = {"Car": {"R40": {"2d@0.7": [90.0, 80.0, 70.0], "3d@0.5": [9.0, 8.0, 7.0], "3d@0.7": [3.0, 2.0, 1.0]}}}
    rows = [{"type": "resume", "step": 10, "changes": {"total_steps": [20, 40]}}]
    rows += [{"type": "train", "step": s, "loss": 1.0, "rcnn_box": 0.1 / s} for s in range(11, 31)]
    rows += [{"type": "val", "step": 30, "epoch": 1, "metrics": metrics}]
    log = tmp_path / "log.jsonl"
    log.write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "curve.png"
    proc = subprocess.run([sys.executable, str(REPO / "scripts" / "plot_training_curve.py"), str(log), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "20 train lines, 1 validations" in proc.stdout, proc.stdout
    assert out.stat().st_size > 1000
