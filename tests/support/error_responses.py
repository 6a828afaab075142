"""A /detect request with one part replaced, and the checks every refused request must pass: the
error JSON (docs/SERVICE.md, "Errors") with its status, code and field, and a server still serving."""

from __future__ import annotations

from tests.support.service import detect_files


def post_detect(client, scene, *, left=None, right=None, calib="scene", params=None, data=None, **types):
    """POST /detect with the scene's pair and calib, except the parts given (``calib=None``: no calib
    part; ``left_type=...``: a part's content type)."""
    calib = scene["calib"] if calib == "scene" else calib
    files = detect_files(scene["left_png"] if left is None else left,
                         scene["right_png"] if right is None else right, calib, **types)
    return client.post("/detect", files=files, params=params or {}, data=data or {})


def assert_error(resp, status: int, code: str | None = None, field: str | None = "any") -> dict:
    """The error document's ``error`` object, after checking its shape, status, code and field
    (``field="any"``: not checked; ``None``: the error names no field)."""
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"].startswith("application/json")
    body = resp.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message", "field"}
    assert isinstance(body["error"]["message"], str) and body["error"]["message"]
    if code is not None:
        assert body["error"]["code"] == code
    if field != "any":
        assert body["error"]["field"] == field, body["error"]
    return body["error"]


def assert_still_healthy(client, scene) -> None:
    """After a refused request: live, ready, and the scene's two objects found."""
    assert client.get("/healthz").status_code == 200
    assert client.get("/readyz").status_code == 200
    resp = post_detect(client, scene)
    assert resp.status_code == 200 and len(resp.json()["objects"]) == 2
