"""`dilu drive` checks every argument before it writes anything (issue 22, item 2)."""

from __future__ import annotations

from pathlib import Path

import pytest

from dilu.cli import main

# An OpenAI-compatible LLM on a port nothing listens on: building the client never connects,
# so an argument check that only passes once the LLM is built still runs in milliseconds
# (and a run that wrongly starts gives up on its first decision).
LLM = [
    *("--llm", "openai", "--base-url", "http://127.0.0.1:9/v1", "--model", "m"),
    *("--max-retries", "0", "--max-steps", "1", "--env-id", "highway-fast-v0", "--quiet"),
]

BAD = {
    "negative-seed": (["--seeds", "-1"], "--seeds"),
    "negative-among-seeds": (["--seeds", "5838", "-7"], "--seeds"),
    "repeated-seed": (["--seeds", "5838", "5838"], "repeat"),
    "zero-max-steps": (["--max-steps", "0"], "--max-steps"),
    "negative-few-shot": (["--few-shot", "-1"], "--few-shot"),
    "sticky-margin": (["--sticky-margin", "3"], "--sticky-margin"),
    "fast-path-score": (["--fast-path-score", "1.5"], "--fast-path-score"),
    "fast-path-without-memory": (["--fast-path", "--memory", "none"], "needs a memory"),
    "missing-memory": (["--memory", "no/such/store"], "does not exist"),
    "zero-max-tokens": (["--max-tokens", "0"], "max_tokens"),
    "zero-timeout": (["--timeout", "0"], "timeout"),
    "negative-retries": (["--max-retries", "-1"], "max_retries"),
    "negative-temperature": (["--temperature", "-0.5"], "temperature"),
    "bad-base-url": (["--base-url", "localhost:8000"], "base_url"),
    "bad-setting": (["--setting", "nowhere"], "lane-L-density-D"),
}


@pytest.mark.parametrize(("extra", "needle"), BAD.values(), ids=BAD.keys())
def test_a_bad_argument_is_one_line_exit_2_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], needle: str
) -> None:
    out = tmp_path / "run"
    code = main(["drive", *LLM, "--memory", "seed", "--out", str(out), *extra])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("dilu: error: ") and err.count("\n") == 1, err
    assert needle in err
    assert "Traceback" not in err
    assert not out.exists(), "a refused run must leave no output folder"


def test_an_out_path_that_is_a_file_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "taken"
    out.write_text("not a folder\n")
    assert main(["drive", *LLM, "--memory", "none", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and err.count("\n") == 1
    assert out.read_text() == "not a folder\n"


def test_an_out_folder_holding_an_earlier_drive_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "decisions.jsonl").write_text('{"seed": 1}\n')
    assert main(["drive", *LLM, "--memory", "none", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "already holds" in err and err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["decisions.jsonl"]
