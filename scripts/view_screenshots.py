"""Take the screenshots of docs/view.md: dilu view over results/ and a small staged learning run.

    .venv/bin/python scripts/view_screenshots.py [--out docs/images/view]

Needs the view extra, selenium, Pillow and Debian's chromium and chromium-driver
(scripts/bootstrap test installs them). Serves results/fast-safe, results/learning/out and a
staged learning run made here against a fake OpenAI server, opens each page in headless
Chromium, and writes a small PNG of it.
"""

from __future__ import annotations

import argparse
import io
import socket
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import uvicorn
from PIL import Image
from selenium import webdriver
from selenium.webdriver.chrome.options import Options
from selenium.webdriver.chrome.service import Service

from dilu.cli import main
from dilu.testing.openai_server import FakeOpenAIServer
from dilu.view import ServedFolder, create_app

ROOT = Path(__file__).resolve().parents[1]
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1280,900",
)
REPLIES = [
    "Vehicle ahead in my lane is far; I keep my lane and speed.\nFinal decision: 1",
    "The car ahead is slower and close; I slow down.\nFinal decision: 4",
    "The right lane is free ahead and behind; I change to it.\nFinal decision: 2",
]


@contextmanager
def served(folder: Path, reviewer: str) -> Iterator[str]:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    app = create_app(ServedFolder(folder), reviewer=reviewer)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(10)


def shoot(driver: webdriver.Chrome, url: str, path: Path, height: int = 1000) -> None:
    driver.set_window_size(1280, height)
    driver.get(url)
    png = driver.get_screenshot_as_png()
    image = Image.open(io.BytesIO(png)).convert("RGB")
    image = image.resize((image.width * 3 // 4, image.height * 3 // 4), Image.Resampling.LANCZOS)
    image = image.quantize(colors=96, method=Image.Quantize.MEDIANCUT)
    image.save(path, optimize=True)
    print(f"{path}: {path.stat().st_size // 1024} KiB")


def staged_run(where: Path) -> Path:
    with FakeOpenAIServer(reply=REPLIES) as server:
        code = main(
            [
                "learn",
                "--seeds",
                "300",
                "301",
                "--max-steps",
                "8",
                "--memory",
                str(where / "memory"),
                "--mode",
                "staged",
                "--staged-out",
                str(where / "staged"),
                "--reflector",
                "teacher",
                "--success-max",
                "3",
                "--out",
                str(where / "learn"),
                "--quiet",
                "--llm",
                "openai",
                "--base-url",
                server.base_url,
                "--model",
                "scripted",
            ]  # fmt: skip
        )
    assert code == 0, "the staged learning run failed"
    return where / "learn"


def main_(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    options = Options()
    options.binary_location = "/usr/bin/chromium"
    with tempfile.TemporaryDirectory() as tmp:
        for flag in FLAGS:
            options.add_argument(flag)
        options.add_argument(f"--user-data-dir={tmp}/profile")
        driver = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=options)
        try:
            evaluation = ROOT / "results" / "fast-safe"
            with served(evaluation, "docs") as url:
                folder = ServedFolder(evaluation)
                shoot(
                    driver, f"{url}/runs?seed=5838&sort=success_steps&order=desc", out / "runs.png"
                )
                vetoed = next(
                    e
                    for e in folder.episodes()
                    if e.agent == "dilu-fast-safe" and e.setting == "lane-5-density-3"
                )
                shoot(driver, f"{url}/runs/{vetoed.ref}", out / "episode.png")
                shoot(
                    driver,
                    f"{url}/compare?setting=lane-5-density-2.5&seed=5838&a=dilu-fast-path"
                    "&b=dilu-fast-safe&step=9",
                    out / "compare.png",
                    height=700,
                )
            learning = ROOT / "results" / "learning" / "out"
            with served(learning, "docs") as url:
                episode = next(e for e in ServedFolder(learning).episodes() if e.decisions >= 10)
                shoot(driver, f"{url}/runs/{episode.ref}/4", out / "decision.png", height=1150)
                shoot(driver, f"{url}/learning", out / "learning.png", height=1100)
                shoot(driver, f"{url}/memory?kind=correction", out / "memories.png", height=800)
                store = ServedFolder(learning).stores["memory"].path
                assert store is not None
                from dilu.memory.faiss_store import FaissMemoryStore

                correction = next(
                    e for e in FaissMemoryStore.open(store) if e.kind.value == "correction"
                )
                shoot(
                    driver, f"{url}/memory/memory/{correction.id}", out / "memory.png", height=1100
                )
            with served(staged_run(Path(tmp)), "docs") as url:
                shoot(driver, f"{url}/review", out / "review.png", height=1000)
        finally:
            driver.quit()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "images" / "view")
    main_(parser.parse_args().out)
