"""The user docs against the code: what docs/SERVICE.md lists of ``GET /v1/model`` is what the packaged
model's server returns (both ways), and the model card names the packaged model's version."""

from __future__ import annotations

import re

from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import ServiceSettings, default_model_path
from tests.support import REPO
from tests.support.service import wait_ready


def _documented_model_fields() -> set[str]:
    """The backticked names in the first column of the table under docs/SERVICE.md's ``GET /v1/model``."""
    section = (REPO / "docs" / "SERVICE.md").read_text().split("## GET /v1/model", 1)[1].split("\n## ", 1)[0]
    fields = set()
    for line in section.splitlines():
        if line.startswith("| `"):
            fields |= set(re.findall(r"`([a-z_0-9]+)`", line.split("|")[1]))
    return fields


def test_the_v1_model_fields_are_the_documented_ones() -> None:
    with TestClient(create_app(ServiceSettings(model=default_model_path(), threads=1))) as client:
        wait_ready(client, timeout_s=120)
        doc = client.get("/v1/model").json()
    documented = _documented_model_fields()
    assert documented == set(doc), (sorted(documented - set(doc)), sorted(set(doc) - documented))
    card = (REPO / "service" / "models" / "MODEL_CARD.md").read_text()
    assert card.splitlines()[0].endswith(f"{doc['version']} (`service/models/default.onnx`)"), card.splitlines()[0]
    assert str(doc["confidence_3d"]["min_score_3d"]) in card
