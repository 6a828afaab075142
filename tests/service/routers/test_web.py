"""The web page (GET /, its files, the demo pair), offline /docs and /redoc, format=png, corners_left.

The page itself is driven in a real browser by tests/browser (marker ``browser``); here are the
HTTP-level promises: what the page and the docs pages load, all from this server.
"""

from __future__ import annotations

import re
from html.parser import HTMLParser
from urllib.parse import urljoin
from pathlib import Path

import cv2
import numpy as np
import pytest
from tests.support.service import detect_files

from geometry.calib import RectifiedStereo
from geometry.projection import add_image_corners
from service.schemas import DetectResponse
from service.inference.visualize import render
from tests.support import REPO

DEMO = REPO / "service" / "demo"
_EXTERNAL = re.compile(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}", re.IGNORECASE)


class _Page(HTMLParser):
    """Collects the tags, with their attributes, of one HTML page."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str | None]]] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append((tag, dict(attrs)))

    def find(self, tag: str, **attrs: str) -> list[dict[str, str | None]]:
        return [a for t, a in self.tags if t == tag and all(a.get(k) == v for k, v in attrs.items())]

    def urls(self) -> list[str]:
        return [a[k] for _, a in self.tags for k in ("src", "href") if a.get(k)]


def _parse(html: str) -> _Page:
    page = _Page()
    page.feed(html)
    return page


def _assert_local_and_served(client, page: _Page, html: str, base: str) -> None:
    assert not _EXTERNAL.search(html), _EXTERNAL.search(html).group(0)
    for link in page.urls():
        if link.startswith("#"):
            continue
        url = urljoin(base, link)
        assert url.startswith("/") and not url.startswith("//"), link
        r = client.get(url)
        assert r.status_code == 200, (url, r.status_code)
        if url.startswith("/static/"):  # the page's own files; the docs bundles hold URLs they never fetch
            assert not _EXTERNAL.search(r.text.replace("http://www.w3.org/", "")), url


def test_index_has_the_form_and_loads_only_local_files(client) -> None:
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    page = _parse(r.text)
    for name in ("left", "right", "calib"):
        (inp,) = page.find("input", name=name)
        assert inp["type"] == "file"
        assert page.find("label", **{"for": inp["id"]}), f"no label for {name}"
    assert page.find("button", type="submit")
    assert page.find("button", id="demo")
    assert page.find("input", name="align", type="checkbox")
    assert page.find("input", name="score_threshold")
    assert page.find("link", rel="icon")
    _assert_local_and_served(client, page, r.text, "/")


def test_favicon_static_and_demo_files(client) -> None:
    r = client.get("/favicon.ico")
    assert r.status_code == 200 and r.headers["content-type"].startswith("image/svg+xml")
    for name in ("left.png", "right.png", "calib.txt"):
        r = client.get(f"/demo/{name}")
        assert r.status_code == 200 and r.content == (DEMO / name).read_bytes()
    for bad in ("/static/nope.js", "/static/..%2Fapp.py", "/demo/label.txt", "/demo/..%2F__init__.py",
                "/docs-assets/core.py"):
        r = client.get(bad)
        assert r.status_code == 404, bad
        assert r.json()["error"]["code"] == "not_found"


@pytest.mark.parametrize("path,script", [("/docs", "/docs-assets/swagger-ui-bundle.js"),
                                         ("/redoc", "/docs-assets/redoc.standalone.js")])
def test_docs_pages_work_offline(client, path, script) -> None:
    r = client.get(path)
    assert r.status_code == 200
    page = _parse(r.text)
    assert script in page.urls()  # FastAPI's pages name their assets from the root (or root_path)
    assert "cdn." not in r.text and "fonts.googleapis" not in r.text
    _assert_local_and_served(client, page, r.text, path)
    bundle = client.get(script).text
    assert len(bundle) > 100_000  # the real bundle, not a placeholder
    assert "cdn.redoc.ly" not in bundle


def test_openapi_lists_png(client) -> None:
    params = client.get("/openapi.json").json()["paths"]["/detect"]["post"]["parameters"]
    (fmt,) = [p for p in params if p["name"] == "format"]
    assert set(fmt["schema"]["enum"]) == {"json", "kitti", "png"}


def test_json_has_projected_corners(client, scene) -> None:
    files = detect_files(scene["left_png"], scene["right_png"], scene["calib"])
    body = client.post("/detect", files=files).json()
    DetectResponse.model_validate(body)
    assert len(body["objects"]) == 2
    stereo: RectifiedStereo = scene["stereo"]
    for obj in body["objects"]:
        expected = stereo.project_left(np.asarray(obj["corners"]))
        np.testing.assert_allclose(np.asarray(obj["corners_left"]), expected, atol=0.006)


def test_corners_left_is_null_behind_the_camera(scene) -> None:
    near = [[x, 1.5, z] for x, z in [(-1, 0.05), (1, 0.05), (1, 4), (-1, 4)]]
    far = [[x, 1.5, z] for x, z in [(-1, 10), (1, 10), (1, 14), (-1, 14)]]
    doc = {"objects": [{"corners": near + [[x, 0, z] for x, _, z in near]},
                       {"corners": far + [[x, 0, z] for x, _, z in far]}]}
    add_image_corners(doc, scene["stereo"])
    assert doc["objects"][0]["corners_left"] is None
    assert np.asarray(doc["objects"][1]["corners_left"]).shape == (8, 2)
    assert add_image_corners({"objects": []}, scene["stereo"]) == {"objects": []}


def test_png_is_the_visualize_drawing(client, scene) -> None:
    files = detect_files(scene["left_png"], scene["right_png"], scene["calib"])
    doc = client.post("/detect", files=files).json()
    r = client.post("/detect", params={"format": "png"}, files=files)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert "render;dur=" in r.headers["server-timing"] and "network;dur=" in r.headers["server-timing"]
    picture = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    h, w = scene["left"].shape[:2]
    assert picture.shape == (h, w + h, 3)
    expected = render(scene["left"], doc, scene["stereo"])
    assert np.array_equal(picture, expected)
    # the boxes are drawn: the picture differs from the plain left image where the boxes are
    assert np.abs(picture[:, :w].astype(int) - scene["left"][:, :, ::-1]).max() > 100


def test_png_errors_stay_json(client, scene) -> None:
    r = client.post("/detect", params={"format": "png"},
                    files=detect_files(b"not an image", scene["right_png"], scene["calib"]))
    assert r.status_code == 400 and r.json()["error"]["field"] == "left"
    r = client.post("/detect", params={"format": "gif"},
                    files=detect_files(scene["left_png"], scene["right_png"], scene["calib"]))
    assert r.status_code == 422 and r.json()["error"]["field"] == "format"
