"""The serving path loads only what it runs: no evaluation, batch or command-line code, no torch.

A fresh interpreter (the test process has imported everything already) builds the app with the
packaged model, loads it, answers one /detect on the demo pair, and reports which modules were
loaded at each step. onnxruntime, the chosen backend's runtime, is imported when the model loads,
not by ``create_app``; OpenVINO, another backend's, never.
"""

from __future__ import annotations

import json
import subprocess
import sys

from tests.support import REPO

_CHILD = r"""
import json, sys, time
from fastapi.testclient import TestClient
from service.app import create_app
from service.settings import ServiceSettings, default_model_path, demo_dir

steps = {"import": sorted(sys.modules)}
app = create_app(ServiceSettings(model=default_model_path()))
steps["create_app"] = sorted(sys.modules)
with TestClient(app) as client:
    deadline = time.monotonic() + 120
    while client.get("/readyz").status_code != 200:
        assert time.monotonic() < deadline, "the model did not load"
        time.sleep(0.05)
    steps["loaded"] = sorted(sys.modules)
    d = demo_dir()
    files = {"left": (d / "left.png").read_bytes(), "right": (d / "right.png").read_bytes(),
             "calib": (d / "calib.txt").read_bytes()}
    response = client.post("/detect", files=files)
    assert response.status_code == 200 and response.json()["objects"], response.text
    steps["detect"] = sorted(sys.modules)
print(json.dumps(steps))
"""

# what the serving path must never load: module name prefixes (a package and its submodules)
NEVER = ("geometry.eval", "service.batch", "stereo_rcnn", "openvino", "torch", "model", "export")


def _loaded(names: list[str], prefix: str) -> list[str]:
    return [n for n in names if n == prefix or n.startswith(prefix + ".")]


def test_serving_loads_no_evaluation_batch_or_cli_code() -> None:
    proc = subprocess.run([sys.executable, "-c", _CHILD], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    steps = json.loads(proc.stdout.strip().splitlines()[-1])
    for step, names in steps.items():
        for prefix in NEVER:
            assert not _loaded(names, prefix), f"{step} loaded {_loaded(names, prefix)}"
    # the runtime comes with the backend it belongs to, when the model is loaded
    assert not _loaded(steps["create_app"], "onnxruntime")
    assert _loaded(steps["loaded"], "onnxruntime")
    # the run-time pipeline is what serves: it is there (the check above is not vacuous)
    assert "geometry.pipeline.confidence" in steps["loaded"] and "service.inference.detector" in steps["import"]
