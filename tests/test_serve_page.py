"""The operators' page in a real headless Chromium: it shows the last result and updates itself."""

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")
pytest.importorskip("selenium.webdriver")

from _serve import (  # noqa: E402
    Server,
    alarm_image,
    encode,
    have_chromium,
    headless_chromium,
    post_image,
    scene_images,
)
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

pytestmark = pytest.mark.skipif(
    not have_chromium(),
    reason="needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)",
)


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    server = Server(tmp_path_factory.mktemp("page"), "--keep", "kept").start()
    yield server
    server.stop()


def _shows(driver, record_id):
    """The page shows `record_id` as the last result, its overlay image loaded."""
    return driver.execute_script(
        "const img = document.getElementById('last-image');"
        "return document.getElementById('last-id').textContent === arguments[0]"
        " && img.complete && img.naturalWidth === 1280 && img.dataset.id === arguments[1];",
        f"#{record_id}",
        str(record_id),
    )


def test_page_shows_the_last_result_and_a_newer_one(cell):
    first = post_image(cell.port, encode(scene_images(1)[0], ".png"))[2]
    with headless_chromium() as driver:
        driver.get(f"http://127.0.0.1:{cell.port}/")
        wait = WebDriverWait(driver, 30, poll_frequency=0.2)
        wait.until(lambda d: _shows(d, first["id"]))
        assert driver.find_element("id", "last-state").text == "OK"
        assert driver.find_element("id", "ok").text == "1"
        rows = driver.find_elements("css selector", "#last-points tbody tr")
        assert len(rows) == 2
        assert rows[0].text.split()[1] == f"{first['points'][0]['x']:.2f}"
        # A newer request: the page picks it up without a reload.
        marker = driver.execute_script("window.__same_page = 1; return 1;")
        second = post_image(cell.port, encode(alarm_image(), ".png"))[2]
        assert not second["ok"]
        wait.until(lambda d: _shows(d, second["id"]))
        assert driver.execute_script("return window.__same_page;") == marker
        assert driver.find_element("id", "last-state").text.startswith("ALARM: 1 of 2")
        assert driver.find_element("id", "alarm").text == "1"
        alarms = driver.find_element("id", "alarms").text
        assert "few_rois" in alarms


def test_page_sends_the_token_from_the_url_fragment(tmp_path):
    token = "page-token-0123456789abcdef"
    (tmp_path / "token").write_text(token)
    server = Server(tmp_path, "--token-file", str(tmp_path / "token")).start()
    try:
        record = post_image(server.port, encode(scene_images(1)[0], ".png"), token=token)[2]
        with headless_chromium() as driver:
            wait = WebDriverWait(driver, 30, poll_frequency=0.2)
            driver.get(f"http://127.0.0.1:{server.port}/")
            wait.until(lambda d: "HTTP 401" in d.find_element("id", "conn").text)
            driver.get(f"http://127.0.0.1:{server.port}/#token={token}")
            driver.refresh()
            wait.until(lambda d: _shows(d, record["id"]))
    finally:
        server.stop()
