"""A bad line in an experiences file is reported in one line (issue 22, item 6)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dilu.errors import ConfigError
from dilu.memory import import_experiences, iter_experiences, load_seed_experiences
from dilu.memory.exchange import export_experiences


def _file_with_bad_lines(tmp_path: Path) -> Path:
    path = tmp_path / "experiences.jsonl"
    seeds = load_seed_experiences()[:3]
    export_experiences(seeds, path)
    lines = path.read_text().splitlines()
    wrong_action = json.loads(lines[2])
    wrong_action["action"] = 9
    no_reasoning = json.loads(lines[3])
    del no_reasoning["reasoning"]
    lines[2] = json.dumps(wrong_action)
    lines[3] = json.dumps(no_reasoning)
    path.write_text("\n".join([*lines, "{not json"]) + "\n")
    return path


def test_import_names_every_bad_line_in_one_line_each(tmp_path: Path) -> None:
    path = _file_with_bad_lines(tmp_path)
    with pytest.raises(ConfigError) as caught:
        import_experiences(path)
    message = str(caught.value)
    lines = message.splitlines()
    assert lines[0] == f"{path}: 3 lines are not valid experiences:"
    assert lines[1].startswith("  line 3: action: ") and "(got 9)" in lines[1]
    assert lines[2] == "  line 4: reasoning: Field required"
    assert lines[3].startswith("  line 5: not JSON: ")
    assert len(lines) == 4
    assert "pydantic" not in message and "https://" not in message


def test_iter_experiences_stops_at_the_first_bad_line_with_one_line(tmp_path: Path) -> None:
    path = _file_with_bad_lines(tmp_path)
    with pytest.raises(ConfigError) as caught:
        list(iter_experiences(path))
    message = str(caught.value)
    assert "\n" not in message and "https://" not in message
    assert message.startswith(f"{path}:3: not a valid experience: action: ")


def test_a_long_list_of_bad_lines_is_cut_short(tmp_path: Path) -> None:
    path = tmp_path / "many.jsonl"
    export_experiences(load_seed_experiences()[:1], path)
    header = path.read_text().splitlines()[0]
    path.write_text("\n".join([header, *['{"key": 1}'] * 40]) + "\n")
    with pytest.raises(ConfigError) as caught:
        import_experiences(path)
    lines = str(caught.value).splitlines()
    assert lines[0] == f"{path}: 40 lines are not valid experiences:"
    assert lines[-1] == "  ... and 30 more"
    assert len(lines) == 12
