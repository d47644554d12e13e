"""Small things a first-time user trips over on the command line (issue 22, item 6)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from dilu.cli import main
from dilu.testing.openai_server import FakeOpenAIServer


def _drive_once(
    server: FakeOpenAIServer, out: Path, *flags: str
) -> subprocess.CompletedProcess[str]:
    """One decision of ``dilu drive`` in a fresh interpreter, as a user runs it."""
    command = [
        sys.executable,
        "-m",
        "dilu.cli",
        *flags,
        "drive",
        "--llm",
        "openai",
        "--base-url",
        server.base_url,
        "--model",
        "m",
        "--env-id",
        "highway-fast-v0",
        "--max-steps",
        "1",
        "--quiet",
        "--out",
        str(out),
    ]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)


@pytest.mark.slow
def test_third_party_info_logs_are_quiet_by_default_and_shown_with_verbose(
    tmp_path: Path,
) -> None:
    with FakeOpenAIServer(reply="Clear.\nFinal decision: 1") as server:
        quiet = _drive_once(server, tmp_path / "quiet")
        verbose = _drive_once(server, tmp_path / "verbose", "-v")
    assert quiet.returncode == 0, quiet.stderr
    assert "INFO faiss" not in quiet.stderr and "INFO httpx" not in quiet.stderr, quiet.stderr
    assert verbose.returncode == 0, verbose.stderr
    assert "INFO httpx" in verbose.stderr


def test_drive_help_shows_the_default_base_url(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["drive", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "default: http://127.0.0.1:8000/v1" in help_text


def test_eval_of_a_folder_says_it_is_a_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["eval", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "does not exist" not in err and "is a folder" in err and err.count("\n") == 1


def test_eval_of_a_results_folder_names_the_config_inside(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "config.toml").write_text('name = "x"\n')
    assert main(["eval", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"dilu eval {tmp_path / 'config.toml'} --out {tmp_path}" in err


def test_eval_of_a_missing_file_still_says_it_does_not_exist(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["eval", str(tmp_path / "nothing.toml")]) == 2
    assert "does not exist" in capsys.readouterr().err
