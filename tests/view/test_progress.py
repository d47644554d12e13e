"""dilu.progress: a bar with an ETA on a terminal, plain lines elsewhere."""

from __future__ import annotations

import io

import pytest

from dilu.progress import Progress, format_duration


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_format_duration():
    assert [format_duration(s) for s in (0, 42.4, 60, 185, 3600 * 2 + 600)] == [
        "0 s",
        "42 s",
        "1 min 00 s",
        "3 min 05 s",
        "2 h 10 min",
    ]


def test_plain_lines_are_throttled_and_carry_an_estimate():
    clock, out = Clock(), io.StringIO()
    with Progress(10, label="episodes", done=2, stream=out, interval=30, clock=clock) as bar:
        assert not bar.terminal
        clock.now += 10
        bar.advance()  # the first line is always written
        clock.now += 10
        bar.advance()  # within the interval: no line
        clock.now += 20
        bar.advance()
    lines = out.getvalue().splitlines()
    assert lines == [
        "episodes: 3/10 (30%), 10 s elapsed, about 1 min 10 s left",
        "episodes: 5/10 (50%), 40 s elapsed, about 1 min 07 s left",
    ]  # closing adds no line: the last one already shows this count
    assert "\r" not in out.getvalue() and "\x1b" not in out.getvalue()


def test_the_last_unit_always_gets_a_line_and_close_does_not_repeat_it():
    clock, out = Clock(), io.StringIO()
    bar = Progress(2, label="seeds", stream=out, interval=1000, clock=clock)
    clock.now += 3
    bar.advance()
    clock.now += 3
    bar.advance()
    bar.close()
    bar.close()
    assert out.getvalue().splitlines() == [
        "seeds: 1/2 (50%), 3 s elapsed, about 3 s left",
        "seeds: 2/2 (100%), 6 s elapsed",
    ]


def test_terminal_bar_redraws_in_place_and_prints_lines_above_it(monkeypatch):
    clock, err, out = Clock(), Terminal(), io.StringIO()
    monkeypatch.setattr("sys.stdout", out)
    with Progress(4, label="episodes", stream=err, clock=clock) as bar:
        assert bar.terminal
        clock.now += 5
        bar.advance()
        bar.print("seed 1: completed")
        clock.now += 5
        bar.advance()
    text = err.getvalue()
    assert "\r\x1b[2K" in text
    assert "episodes [" in text and "1/4 (25%)" in text and "ETA 15 s" in text
    assert text.endswith("episodes: 2/4 (50%), 10 s elapsed\n")
    assert out.getvalue() == "seed 1: completed\n"


def test_unknown_total_and_overflow():
    clock, out = Clock(), io.StringIO()
    bar = Progress(None, label="experiences", stream=out, interval=0, clock=clock)
    bar.advance(250)
    assert bar.eta is None
    assert out.getvalue().splitlines()[-1] == "experiences: 250, 0 s elapsed"
    grown = Progress(1, stream=io.StringIO(), interval=0, clock=clock)
    grown.advance(3)
    assert grown.total == 3


def test_disabled_progress_prints_lines_only(monkeypatch):
    err, out = Terminal(), io.StringIO()
    monkeypatch.setattr("sys.stdout", out)
    with Progress(3, stream=err, enabled=False) as bar:
        bar.advance()
        bar.print("a line")
    assert err.getvalue() == "" and out.getvalue() == "a line\n"


def test_bad_counts_are_refused():
    with pytest.raises(ValueError):
        Progress(-1)
    with pytest.raises(ValueError):
        Progress(3, stream=io.StringIO()).advance(-2)


# The commands: plain lines when stderr is not a terminal, a bar when it is.


def _exported(tmp_path):
    from dilu.cli import main

    store = tmp_path / "store"
    assert main(["memory", "init", str(store), "--embedder", "hashing"]) == 0
    assert main(["memory", "export", str(store), str(tmp_path / "seeds.jsonl")]) == 0
    return main, tmp_path / "seeds.jsonl"


def test_memory_import_reports_progress_in_both_modes(tmp_path, capsys, monkeypatch):
    main, exported = _exported(tmp_path)
    capsys.readouterr()
    hashing = ["--embedder", "hashing"]
    assert main(["memory", "import", str(tmp_path / "a"), str(exported), *hashing]) == 0
    captured = capsys.readouterr()
    assert "experiences: 5/5 (100%)" in captured.err and "\r" not in captured.err
    assert "imported 5 experiences" in captured.out
    terminal = Terminal()
    monkeypatch.setattr("sys.stderr", terminal)
    assert main(["memory", "import", str(tmp_path / "b"), str(exported), *hashing]) == 0
    assert "\r\x1b[2K" in terminal.getvalue() and "experiences [" in terminal.getvalue()


def test_eval_and_learn_report_progress(tmp_path, capsys, light):
    import json

    from dilu.cli import main
    from dilu.config import SETTINGS
    from dilu.testing.openai_server import FakeOpenAIServer

    LIGHT, REPLIES = light
    config = {
        "name": "progress",
        "allow_scripted": True,
        "seeds": [61, 62],
        "max_steps": 2,
        "settings": [LIGHT.model_dump(mode="json")],
        "baselines": [],
        "plots": False,
        "runner": {"kind": "sequential"},
        "agents": [{"name": "a", "kind": "dilu", "llm": {"kind": "scripted", "replies": REPLIES}}],
    }
    path = tmp_path / "progress.json"
    path.write_text(json.dumps(config))
    assert main(["eval", str(path), "--out", str(tmp_path / "eval")]) == 0
    err = capsys.readouterr().err
    assert "episodes: 1/2 (50%)" in err and "episodes: 2/2 (100%)" in err
    assert main(["eval", str(path), "--out", str(tmp_path / "eval"), "--seeds", "61", "63"]) == 0
    assert "episodes: 2/2 (100%)" in capsys.readouterr().err, "the recorded episode counts"

    SETTINGS[LIGHT.name] = LIGHT
    try:
        with FakeOpenAIServer(reply=REPLIES) as server:
            args = ["learn", "--setting", LIGHT.name, "--seeds", "71", "--max-steps", "2",
                    "--memory", str(tmp_path / "m"), "--embedder", "hashing", "--reflector", "none",
                    "--out", str(tmp_path / "learn"), "--llm", "openai", "--base-url",
                    server.base_url, "--model", "fake"]  # fmt: skip
            assert main(args) == 0
    finally:
        del SETTINGS[LIGHT.name]
    captured = capsys.readouterr()
    assert "episodes: 1/1 (100%)" in captured.err
    assert "  step  1/2" in captured.out and "seed 71: " in captured.out
