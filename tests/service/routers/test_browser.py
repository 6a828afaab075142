"""The web page in a real browser: Debian's chromium + chromium-driver, driven by selenium.

Marker ``browser`` (out of ``make test``): ``make test-browser`` runs it, and ``.ci/run`` installs the
apt packages first. The packaged model runs on the packaged demo pair, uploaded through the form;
the page must show one ``data-object-index`` row per object of ``POST /detect``. Screenshots go to
``$STEREO_RCNN_SCREENSHOT_DIR`` (the one in docs/SERVICE.md came from there) or the test's tmp dir.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import httpx
import pytest
from tests.support.service import live_server

from service.app import create_app
from service.settings import ServiceSettings, default_model_path
from tests.support import REPO

pytestmark = pytest.mark.browser

DEMO = REPO / "service" / "demo"
CHROMIUM = os.environ.get("STEREO_RCNN_CHROMIUM", "/usr/bin/chromium")
CHROMEDRIVER = os.environ.get("STEREO_RCNN_CHROMEDRIVER", shutil.which("chromedriver") or "/usr/bin/chromedriver")
ROWS = "#object-rows tr[data-object-index]"


@pytest.fixture(scope="module")
def server() -> str:
    app = create_app(ServiceSettings(model=default_model_path(), threads=2))
    with live_server(app) as url:
        deadline = time.monotonic() + 60
        while httpx.get(f"{url}/readyz").status_code != 200:
            assert time.monotonic() < deadline, "the packaged model did not load"
            time.sleep(0.1)
        yield url


@pytest.fixture(scope="module")
def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    for path in (CHROMIUM, CHROMEDRIVER):
        assert Path(path).is_file(), f"{path} missing: apt-get install chromium chromium-driver"
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                "--window-size=1440,1240", "--force-device-scale-factor=1"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()


@pytest.fixture(scope="module")
def shots(tmp_path_factory) -> Path:
    out = os.environ.get("STEREO_RCNN_SCREENSHOT_DIR")
    path = Path(out) if out else tmp_path_factory.mktemp("screenshots")
    path.mkdir(parents=True, exist_ok=True)
    return path


def _wait(driver, condition, timeout_s: float = 90.0):
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(driver, timeout_s, poll_frequency=0.1).until(condition)


def _errors(driver) -> list[str]:
    return [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]


def _foreign_resources(driver, url: str) -> list[str]:
    names = driver.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
    return [n for n in names if not n.startswith(url)]


def _expected_count(url: str) -> int:
    files = {name.split(".")[0]: (name, (DEMO / name).read_bytes()) for name in ("left.png", "right.png", "calib.txt")}
    r = httpx.post(f"{url}/detect", files=files, params={"align": "true"}, timeout=120)
    assert r.status_code == 200, r.text
    return len(r.json()["objects"])


def test_upload_through_the_form(server, browser, shots) -> None:
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    expected = _expected_count(server)
    assert expected >= 1  # the demo pair's cars are found (tests/service/test_packaged_model.py)
    browser.get(f"{server}/")
    _wait(browser, lambda d: "ready" == d.find_element(By.ID, "ready-pill").text)
    # every form control has a label
    unlabelled = browser.execute_script(
        "return [...document.querySelectorAll('input')].filter(i => !i.labels || !i.labels.length).map(i => i.id)")
    assert unlabelled == []
    for name in ("left", "right", "calib"):
        browser.find_element(By.CSS_SELECTOR, f"input[type=file][name={name}]").send_keys(
            str(DEMO / ("calib.txt" if name == "calib" else f"{name}.png")))
    browser.find_element(By.CSS_SELECTOR, "button[type=submit]").click()
    _wait(browser, lambda d: d.find_elements(By.CSS_SELECTOR, ROWS))
    rows = browser.find_elements(By.CSS_SELECTOR, ROWS)
    assert len(rows) == expected
    assert [r.get_attribute("data-object-index") for r in rows] == [str(i) for i in range(expected)]
    # the packaged model carries a 3D confidence: every row shows it
    conf = [float(r.find_element(By.CSS_SELECTOR, "td.score3d").text) for r in rows]
    assert all(0.0 <= c <= 1.0 for c in conf)
    assert "ms" in browser.find_element(By.ID, "timing").text
    assert "network" in browser.find_element(By.ID, "timing").text

    # hovering a row highlights it and redraws the picture
    canvas = browser.find_element(By.ID, "camera")
    before = browser.execute_script("return arguments[0].toDataURL()", canvas)
    ActionChains(browser).move_to_element(rows[0]).perform()
    _wait(browser, lambda d: "active" in rows[0].get_attribute("class"), 5)
    assert browser.execute_script("return arguments[0].toDataURL()", canvas) != before
    browser.save_screenshot(str(shots / "web_ui.png"))
    # keyboard: a focused row is highlighted too
    ActionChains(browser).move_to_element(browser.find_element(By.ID, "detect-form")).perform()
    browser.execute_script("arguments[0].focus()", rows[-1])
    _wait(browser, lambda d: "active" in rows[-1].get_attribute("class"), 5)

    assert _errors(browser) == []
    assert _foreign_resources(browser, server) == []


def test_demo_button_and_error_message(server, browser, tmp_path) -> None:
    from selenium.webdriver.common.by import By

    expected = _expected_count(server)
    browser.get(f"{server}/")
    browser.get_log("browser")  # drop what earlier pages logged
    _wait(browser, lambda d: "ready" == d.find_element(By.ID, "ready-pill").text)
    browser.find_element(By.ID, "demo").click()
    _wait(browser, lambda d: len(d.find_elements(By.CSS_SELECTOR, ROWS)) == expected)
    assert browser.find_element(By.ID, "left").get_attribute("value").endswith("left.png")
    assert _errors(browser) == []

    # an error of the API is shown with its code and message, not a stack
    bad_calib = tmp_path / "calib.txt"
    bad_calib.write_text("P2: 1 2 3\n")
    files = {"left": (DEMO / "left.png").read_bytes(), "right": (DEMO / "right.png").read_bytes(),
             "calib": bad_calib.read_bytes()}
    api = httpx.post(f"{server}/detect", files=files, timeout=60)
    assert api.status_code == 422
    error = api.json()["error"]
    browser.get(f"{server}/")
    browser.find_element(By.ID, "left").send_keys(str(DEMO / "left.png"))
    browser.find_element(By.ID, "right").send_keys(str(DEMO / "right.png"))
    browser.find_element(By.ID, "calib").send_keys(str(bad_calib))
    browser.find_element(By.ID, "submit").click()
    alert = _wait(browser, lambda d: d.find_element(By.ID, "error") if d.find_element(By.ID, "error").is_displayed()
                  else None)
    text = alert.text
    assert "422" in text and error["code"] in text and error["message"] in text
    assert "Traceback" not in text and not browser.find_elements(By.CSS_SELECTOR, ROWS)


@pytest.mark.parametrize("path,rendered", [("/docs", ".swagger-ui .info .title"), ("/redoc", ".api-info h1")])
def test_docs_pages_render_offline(server, browser, shots, path, rendered) -> None:
    from selenium.webdriver.common.by import By

    browser.get("about:blank")
    browser.get_log("browser")  # drop what earlier pages logged
    browser.get(f"{server}{path}")
    title = _wait(browser, lambda d: d.find_elements(By.CSS_SELECTOR, rendered), 60)[0]
    assert "stereo-rcnn" in title.text
    _wait(browser, lambda d: d.find_elements(By.XPATH, "//*[contains(text(), '/detect')]"), 30)
    time.sleep(0.5)  # late image fetches (ReDoc's logo) would show in the resource list
    assert _foreign_resources(browser, server) == []
    assert _errors(browser) == []
    browser.save_screenshot(str(shots / f"{path.strip('/')}.png"))
