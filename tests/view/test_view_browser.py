"""The view in a real browser: Debian's headless Chromium driven through Selenium.

Every page visited is kept as a screenshot, in ``$DILU_VIEW_SCREENSHOTS`` when that is set,
else in pytest's temporary folder (``view-screenshots*``), and checked not to be blank.
"""

from __future__ import annotations

import io
import os
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

webdriver = pytest.importorskip("selenium.webdriver")
pytest.importorskip("uvicorn")
pytest.importorskip("PIL")
from PIL import Image  # noqa: E402
from selenium.common.exceptions import WebDriverException  # noqa: E402
from selenium.webdriver.chrome.options import Options  # noqa: E402
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import Select, WebDriverWait  # noqa: E402

from dilu.memory.faiss_store import FaissMemoryStore  # noqa: E402
from dilu.types import Action  # noqa: E402
from dilu.view import ServedFolder, create_app  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
    "--window-size=1280,900",
)

if not (os.access(CHROMIUM, os.X_OK) and os.access(CHROMEDRIVER, os.X_OK)):
    pytest.skip(
        "needs Debian's chromium and chromium-driver (scripts/bootstrap test installs them)",
        allow_module_level=True,
    )


@pytest.fixture(scope="module")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    chosen = os.environ.get("DILU_VIEW_SCREENSHOTS")
    if chosen:
        Path(chosen).mkdir(parents=True, exist_ok=True)
        return Path(chosen)
    return tmp_path_factory.mktemp("view-screenshots")


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[webdriver.Chrome]:
    options = Options()
    options.binary_location = CHROMIUM
    for flag in FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}")
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()


@contextmanager
def served(folder: Path, reviewer: str = "browser-tester") -> Iterator[str]:
    import uvicorn

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    app = create_app(ServedFolder(folder), reviewer=reviewer)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "the view did not start"
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(10)
        sock.close()


def snap(driver: webdriver.Chrome, shots: Path, name: str) -> None:
    """Keep a screenshot of the whole page and check that it shows something."""
    height = driver.execute_script("return document.documentElement.scrollHeight")
    driver.set_window_size(1280, min(max(int(height) + 40, 600), 2400))
    png = driver.get_screenshot_as_png()
    (shots / f"{name}.png").write_bytes(png)
    pixels = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.float64)
    assert pixels.std() > 12, f"the screenshot of {name} looks blank (std {pixels.std():.1f})"
    assert (pixels < 128).mean() > 0.005, f"the screenshot of {name} shows almost no text"
    driver.set_window_size(1280, 900)


def click(driver: webdriver.Chrome, element) -> None:
    """Click something that loads a new page, and wait until the new page is there.

    The old page is marked with a script variable that the new document does not carry. A check
    made while Chromium swaps the documents can fail with other errors than a stale reference
    (it has answered "Node with given id does not belong to the document"), so any WebDriver
    error during the wait means "not there yet".
    """
    driver.execute_script("window.__diluOldPage = true")
    element.click()
    WebDriverWait(driver, 30, ignored_exceptions=(WebDriverException,)).until(
        lambda d: d.execute_script(
            "return window.__diluOldPage !== true && document.readyState === 'complete'"
        )
    )


def text(driver: webdriver.Chrome) -> str:
    return driver.find_element(By.TAG_NAME, "body").text


def image_loaded(driver: webdriver.Chrome, element) -> bool:
    return bool(
        driver.execute_script(
            "return arguments[0].complete && arguments[0].naturalWidth > 0", element
        )
    )


def test_runs_episode_decision_and_side_by_side(browser, shots, made):
    with served(made["eval"]) as url:
        browser.get(f"{url}/runs")
        assert browser.title.startswith("Runs")
        assert len(browser.find_elements(By.CSS_SELECTOR, "#episodes tbody tr")) == 4
        snap(browser, shots, "runs")
        Select(browser.find_element(By.NAME, "agent")).select_by_visible_text("careful")
        click(browser, browser.find_element(By.CSS_SELECTOR, "form.filters button"))
        rows = browser.find_elements(By.CSS_SELECTOR, "#episodes tbody tr")
        assert len(rows) == 2 and all("careful" in r.text for r in rows)
        click(browser, browser.find_element(By.LINK_TEXT, "success steps"))
        assert "sort=success_steps" in browser.current_url

        click(browser, browser.find_element(By.CSS_SELECTOR, "#episodes tbody tr td a"))
        assert "Timeline" in text(browser)
        snap(browser, shots, "episode")
        click(browser, browser.find_element(By.CSS_SELECTOR, "#timeline tbody tr:nth-child(2) a"))
        frame = browser.find_element(By.ID, "frame")
        assert image_loaded(browser, frame)
        assert (
            "the replay matches the recorded scenes"
            in browser.find_element(By.ID, "replay-check").text
        )
        assert "Final decision" in browser.find_element(By.ID, "answer").text
        assert browser.find_elements(By.CSS_SELECTOR, "#recalled tbody tr")
        snap(browser, shots, "decision")

        click(browser, browser.find_element(By.CSS_SELECTOR, "#recalled tbody tr a"))
        assert "Memory " in browser.find_element(By.TAG_NAME, "h1").text
        browser.back()
        click(browser, browser.find_element(By.ID, "like"))
        assert "most like decision 1" in text(browser)
        snap(browser, shots, "memories-like")

        browser.get(f"{url}/runs")
        click(browser, browser.find_element(By.PARTIAL_LINK_TEXT, "seed 52"))
        frames = browser.find_elements(By.CSS_SELECTOR, "img.frame")
        assert len(frames) == 2 and all(image_loaded(browser, f) for f in frames)
        click(browser, browser.find_element(By.PARTIAL_LINK_TEXT, "decision 1 →"))
        assert "decision 1" in text(browser)
        snap(browser, shots, "compare")


def _memory_with_a_missing_action(store: FaissMemoryStore):
    for e in store:
        missing = [a for a in Action if a not in e.scene.available_actions]
        if missing:
            return e, missing[0]
    raise AssertionError("no seed memory lacks an action")


def _submit(browser, reasoning: str | None = None, action: str | None = None) -> None:
    if reasoning is not None:
        box = browser.find_element(By.ID, "reasoning")
        box.clear()
        box.send_keys(reasoning)
    if action is not None:
        select = browser.find_element(By.ID, "action")
        # The form offers only available actions; a stale or hand-made form may send another.
        browser.execute_script(
            "const s = arguments[0]; s.add(new Option(arguments[1], arguments[1]));"
            "s.value = arguments[1];",
            select,
            action,
        )
    click(browser, browser.find_element(By.ID, "save"))


def test_edits_land_in_the_store_and_bad_ones_lose_nothing(browser, shots, copy):
    store_dir = copy["memory"]
    exp, missing = _memory_with_a_missing_action(FaissMemoryStore.open(store_dir))
    page = f"/memory/memory/{exp.id}"
    with served(store_dir) as url:
        browser.get(f"{url}/memory")
        assert len(browser.find_elements(By.CSS_SELECTOR, "#memories tbody tr")) == 5
        snap(browser, shots, "memories")
        browser.get(url + page)
        snap(browser, shots, "memory")

        _submit(browser, f"Change lanes.\nFinal decision: {missing.value}", missing.name)
        assert "was not available in this scene" in browser.find_element(By.ID, "errors").text
        assert f"Final decision: {missing.value}" in browser.find_element(
            By.ID, "reasoning"
        ).get_attribute("value")
        snap(browser, shots, "memory-refused")
        _submit(browser, " ", exp.action.name)
        assert "the reasoning is empty" in browser.find_element(By.ID, "errors").text
        assert FaissMemoryStore.open(store_dir).get(exp.id) == exp, "a refused edit changes nothing"

        _submit(browser, "The gap is fine.\nFinal decision: 1", "IDLE")
        assert "Saved to" in browser.find_element(By.ID, "saved").text

        # Two tabs on the same memory: the second save is refused and keeps its text.
        first = browser.current_window_handle
        browser.switch_to.new_window("tab")
        browser.get(url + page)
        second = browser.current_window_handle
        browser.switch_to.window(first)
        browser.get(url + page)
        _submit(browser, "Tab one.\nFinal decision: 1")
        assert browser.find_elements(By.ID, "saved")
        browser.switch_to.window(second)
        _submit(browser, "Tab two.\nFinal decision: 1")
        assert "changed by another edit" in browser.find_element(By.ID, "conflict").text
        assert "Tab two." in browser.find_element(By.ID, "reasoning").get_attribute("value")
        snap(browser, shots, "memory-conflict")
        browser.close()
        browser.switch_to.window(first)

        # Another program saves the store meanwhile.
        browser.get(url + page)
        outside = FaissMemoryStore.open(store_dir)
        outside.remove([e.id for e in outside if e.id != exp.id][:1])
        outside.save()
        _submit(browser, "After the outside change.\nFinal decision: 1")
        assert "store on disk changed" in browser.find_element(By.ID, "conflict").text
        assert "After the outside change." in browser.find_element(
            By.ID, "reasoning"
        ).get_attribute("value")
        _submit(browser)  # the page now carries the new version: saving again works
        assert browser.find_elements(By.ID, "saved")

        browser.get(f"{url}/files//etc/passwd")
        assert "outside the served folder" in text(browser)
        snap(browser, shots, "outside")

    assert (
        FaissMemoryStore.open(store_dir).get(exp.id).reasoning
        == "After the outside change.\nFinal decision: 1"
    )
    with served(store_dir) as url:  # a new server on the same store shows the edit
        browser.get(url + page)
        assert "After the outside change." in browser.find_element(
            By.ID, "reasoning"
        ).get_attribute("value")
        assert "browser-tester" in browser.find_element(By.ID, "provenance").text
        click(browser, browser.find_element(By.CSS_SELECTOR, "#delete button"))
        assert f"Deleted memory {exp.id}" in text(browser)
    assert FaissMemoryStore.open(store_dir).get(exp.id) is None


def test_review_staged_memories_and_the_learning_curve(browser, shots, copy):
    staged = list(FaissMemoryStore.open(copy["root"] / "staged"))
    assert len(staged) >= 2
    with served(copy["learn"], reviewer="rita") as url:
        browser.get(f"{url}/learning")
        assert browser.find_element(By.CSS_SELECTOR, "#curve svg").size["height"] > 100
        assert len(browser.find_elements(By.CSS_SELECTOR, "#learning-log tbody tr")) == 2
        snap(browser, shots, "learning")

        browser.get(f"{url}/review")
        snap(browser, shots, "review")
        keep, drop = staged[0], staged[1]
        box = browser.find_element(By.ID, f"m-{keep.id}")
        area = box.find_element(By.NAME, "reasoning")
        area.clear()
        area.send_keys(f"Reviewed: this is right.\nFinal decision: {keep.action.value}")
        click(browser, box.find_element(By.CSS_SELECTOR, "button[value=approve]"))
        reject = browser.find_element(By.ID, f"m-{drop.id}")
        click(browser, reject.find_element(By.CSS_SELECTOR, "button[value=reject]"))
        assert "1 approved, 1 rejected" in browser.find_element(By.ID, "commit").text
        click(browser, browser.find_element(By.CSS_SELECTOR, "#commit button"))
        assert "Committed: 1 approved" in text(browser)
        assert browser.find_elements(By.CSS_SELECTOR, "#review-log tbody tr")
        snap(browser, shots, "review-committed")

    stored = FaissMemoryStore.open(copy["root"] / "learn-memory").get(keep.id)
    assert stored.reasoning.startswith("Reviewed: this is right.")
    assert stored.provenance.reviewed_by == "rita" and stored.provenance.reviewed_at is not None
    left = FaissMemoryStore.open(copy["root"] / "staged")
    assert left.get(keep.id) is None and left.get(drop.id) is None and len(left) == len(staged) - 2
