"""The process runner leaves nothing behind when its parent is killed or told to stop (issue 22, 3).

Each test starts a real parent process, waits until its pool's workers are busy, then
kills it (SIGKILL) or asks it to stop (SIGTERM) and checks that the workers and the
multiprocessing resource tracker are gone within seconds instead of living on under PID 1.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc"),
]

# A task whose agent factory notes its worker's pid and then blocks: the worker stays busy
# until something ends it.
JOB = """
import os
import time
from pathlib import Path


def stuck_agent(marks):
    Path(marks, f"{os.getpid()}.pid").write_text("busy")
    time.sleep(600)
"""

PARENT = """
import functools
import sys

sys.path.insert(0, {here!r})

from dilu.config import HighwaySetting
from dilu.eval.report import AgentInfo
from dilu.eval.runner import EpisodeTask, ProcessRunner, highway_env
from job import stuck_agent

if __name__ == "__main__":
    tasks = [
        EpisodeTask(
            agent=functools.partial(stuck_agent, {marks!r}),
            info=AgentInfo(name="stuck"),
            setting=HighwaySetting(name="tiny", lanes=3, duration=6),
            seed=seed,
            max_steps=None,
            env_factory=highway_env,
            detail="summary",
            fingerprint=str(seed),
        )
        for seed in range(4)
    ]
    for record in ProcessRunner(workers=2, threads={threads}).run(tasks):
        print(record.seed, flush=True)
"""


def _children(pid: int) -> set[int]:
    """The live processes whose parent is ``pid``."""
    found = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[1]) == pid and fields[0] != "Z":
            found.add(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie no one reaps has ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _end_leftovers(pids: set[int]) -> None:
    """Kill what a failed check left running, so a failing test leaves nothing behind."""
    for pid in pids:
        if _alive(pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def _wait_for(condition: object, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():  # type: ignore[operator]
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def _start_busy_pool(tmp_path: Path, threads: int) -> tuple[subprocess.Popen[bytes], set[int]]:
    """A parent process whose two workers are busy; returns it and its children."""
    marks = tmp_path / "marks"
    marks.mkdir()
    (tmp_path / "job.py").write_text(JOB)
    script = tmp_path / "parent.py"
    script.write_text(PARENT.format(here=str(tmp_path), marks=str(marks), threads=threads))
    # Files, not pipes: a worker that outlives its parent would hold a pipe open.
    with open(tmp_path / "parent.log", "w") as log:
        parent = subprocess.Popen([sys.executable, str(script)], stdout=log, stderr=log)
    try:
        _wait_for(lambda: len(list(marks.iterdir())) >= 2, 120, "two busy workers")
    except AssertionError:
        _end_leftovers({parent.pid, *_children(parent.pid)})
        raise
    children = _children(parent.pid)
    workers = {int(p.stem) for p in marks.iterdir()}
    assert workers <= children, (workers, children)
    return parent, children


@pytest.mark.parametrize("threads", [1, 2])
def test_workers_and_tracker_exit_soon_after_the_parent_is_killed(
    tmp_path: Path, threads: int
) -> None:
    parent, children = _start_busy_pool(tmp_path, threads)
    assert len(children) >= 3, "two workers and the resource tracker"
    parent.kill()
    parent.wait(timeout=10)
    try:
        _wait_for(lambda: not any(_alive(p) for p in children), 15, f"{children} to exit")
    finally:
        _end_leftovers(children)


def _eval_config(tmp_path: Path) -> Path:
    config = tmp_path / "slow.toml"
    config.write_text(
        textwrap.dedent(
            """
            name = "sigterm"
            seeds = [5838, 2421, 7294, 4309]
            baselines = ["teacher"]

            [[settings]]
            name = "lane-4-density-2"

            [runner]
            kind = "process"
            workers = 2
            """
        )
    )
    return config


def test_sigterm_ends_an_eval_like_ctrl_c(tmp_path: Path) -> None:
    out = tmp_path / "out"
    command = [sys.executable, "-m", "dilu.cli", "eval", str(_eval_config(tmp_path))]
    stderr = tmp_path / "stderr.txt"
    with open(tmp_path / "stdout.txt", "w") as log, open(stderr, "w") as errors:
        parent = subprocess.Popen(
            [*command, "--out", str(out), "--quiet"], stdout=log, stderr=errors
        )

    def workers() -> set[int]:
        return {p for p in _children(parent.pid) if "spawn_main" in _cmdline(p)}

    _wait_for(lambda: len(workers()) >= 2, 120, "two worker processes")
    time.sleep(2.0)  # let them start their episodes
    children = _children(parent.pid)
    parent.send_signal(signal.SIGTERM)
    try:
        code = parent.wait(timeout=30)
        err = stderr.read_text()
        assert code == 128 + signal.SIGTERM, err
        assert err.strip().splitlines()[-1] == "dilu: terminated", err
        assert "Traceback" not in err, err
        _wait_for(lambda: not any(_alive(p) for p in children), 15, f"{children} to exit")
    finally:
        _end_leftovers({parent.pid, *children})


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def test_the_cli_puts_back_the_sigterm_handler_it_replaced() -> None:
    from dilu.cli import main

    before = signal.getsignal(signal.SIGTERM)
    assert main(["eval", "no-such-config.toml"]) == 2
    assert signal.getsignal(signal.SIGTERM) is before
