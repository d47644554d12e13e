"""The DiLu paper's own memory: reading a Chroma 0.3 parquet folder and importing it."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest

from dilu.cli import main
from dilu.decode import FinalLineDecoder
from dilu.errors import ConfigError, MissingDependencyError
from dilu.memory import FaissMemoryStore
from dilu.memory.paper import parse_paper_response, read_paper_memory
from dilu.types import Action, ExperienceKind

NEEDS_PARQUET = "needs pyarrow, the 'parquet' extra: pip install 'dilu[parquet]'"
COLLECTION = "981608ea-0822-4351-8ddb-792fc3a424ff"

DESCRIPTION = (
    "You are driving on a road with 4 lanes, and you are currently driving in the second "
    "lane from the left. Your speed is 25.00 m/s, acceleration is 0.00 m/s^2, and lane "
    "position is 363.14 m.\nThere are other vehicles driving around you, and below is their "
    "basic information:\n- Vehicle `912` is driving on the same lane of you and is ahead of "
    "you. The speed of it is 23.30 m/s, acceleration is 0.00 m/s^2, and lane position is "
    "382.33 m."
)
ACTIONS = (
    "IDLE - remain in the current lane with current speed Action_id: 1\n"
    "Turn-left - change lane to the left of the current lane Action_id: 0\n"
    "Deceleration - decelerate the vehicle Action_id: 4"
)
QUESTION = (
    "Above messages are some examples of how you make a decision successfully in the past. "
    "Those scenarios are similar to the current scenario. You should refer to those examples "
    "to make a decision for the current scenario. \n\nHere is the current scenario:\n"
    f"#### Driving scenario description:\n{DESCRIPTION}\n#### Driving Intensions:\n"
    f"Drive safely and avoid collisons\n#### Available actions:\n{ACTIONS}\n\n"
    "You can stop reasoning once you have a valid action to take. \n"
)
SLOW_DOWN = (
    "- The car `912` ahead is 19.19 m away and 1.7 m/s slower, so I should not accelerate.\n"
    "- Now my only option is to slow down to keep me safe.\n"
    "Final Answer: Deceleration\n\nResponse to user:#### 4\n"
)
CORRECTED = (
    "#### I have made a misake before and below is my self-reflection:\n"
    "Keep a safe distance before keeping speed behind a slower car.\n"
    "#### Corrected version of ChatGPT response:\n"
    "The car ahead is close and slower, so I must decelerate.\nResponse to user:#### 4"
)


def _row(number: int, metadata: Any, document: str | None = None) -> dict[str, Any]:
    return {
        "collection_uuid": COLLECTION,
        "uuid": f"00000000-0000-0000-0000-{number:012d}",
        "embedding": [0.01 * (number + 1)] * 1536,
        "document": document if document is not None else f"{DESCRIPTION} (frame {number})",
        "id": f"paper-{number}",
        "metadata": metadata if isinstance(metadata, str) else json.dumps(metadata),
    }


def _meta(response: str, action: Any, comments: str = "no-mistake-direct") -> dict[str, Any]:
    return {
        "human_question": QUESTION,
        "LLM_response": response,
        "action": action,
        "comments": comments,
    }


GOOD_ROWS = [
    _row(0, _meta(SLOW_DOWN, 4)),
    # The official code stores a correction with the action it corrects.
    _row(1, _meta(CORRECTED, 1, "mistake-correction")),
    _row(2, _meta("Nothing is near, keep going.\nResponse to user:####1", 1, "")),
    _row(3, _meta("The lane is empty.\nFinal decision: 3", 3)),
]
BAD_ROWS = [
    _row(4, _meta(SLOW_DOWN, 7)),
    _row(5, _meta("I will slow down.\nResponse to user:#### Deceleration", 4)),
    _row(6, "{not json"),
]


def write_folder(
    pq: Any, folder: Path, rows: list[dict[str, Any]], collections: bool = True
) -> Path:
    """A Chroma 0.3 folder as the official repository holds it (parquet files only)."""
    import pyarrow as pa

    folder.mkdir(parents=True, exist_ok=True)
    schema = pa.schema(
        [
            ("collection_uuid", pa.string()),
            ("uuid", pa.string()),
            ("embedding", pa.list_(pa.float64())),
            ("document", pa.string()),
            ("id", pa.string()),
            ("metadata", pa.string()),
        ]
    )
    pq.write_table(pa.Table.from_pylist(rows, schema=schema), folder / "chroma-embeddings.parquet")
    if collections:
        names = pa.table({"uuid": [COLLECTION], "name": ["langchain"], "metadata": [None]})
        pq.write_table(names, folder / "chroma-collections.parquet")
    return folder


@pytest.fixture
def pq() -> Any:
    return pytest.importorskip("pyarrow.parquet", reason=NEEDS_PARQUET)


@pytest.fixture
def paper_folder(pq: Any, tmp_path: Path) -> Path:
    return write_folder(pq, tmp_path / "memories" / "20_mem", GOOD_ROWS + BAD_ROWS)


def run(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    code = main(["memory", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize(
    ("text", "action"),
    [
        (SLOW_DOWN, Action.SLOWER),
        (CORRECTED, Action.SLOWER),
        ("Keep it.\nResponse to user:####1", Action.IDLE),
        ("Go left.\nResponse to user: #### `0`.", Action.LANE_LEFT),
        ("Speed up.\nFinal decision: 3", Action.FASTER),
        ("Slow.\nFinal Answer: Deceleration", None),  # a name the decoder does not know
        ("Slow.\nResponse to user:#### Deceleration", None),
        ("Right.\nResponse to user:#### 5", None),
        ("Right.\nResponse to user:#### 2 because it is free", None),
        ("I am not sure.", None),
    ],
)
def test_paper_responses_end_in_a_decision_the_library_reads(
    text: str, action: Action | None
) -> None:
    parsed = parse_paper_response(text)
    if action is None:
        assert parsed is None
        return
    assert parsed is not None and parsed.action is action
    assert parsed.reasoning.endswith(f"\nFinal decision: {action.value}")
    assert "Response to user" not in parsed.reasoning.splitlines()[-2]
    assert FinalLineDecoder().parse(parsed.reasoning, list(Action)) is action


def test_reading_keeps_good_rows_with_provenance_and_lists_bad_ones(paper_folder: Path) -> None:
    paper = read_paper_memory(paper_folder)
    assert paper.path == paper_folder / "chroma-embeddings.parquet"
    assert (paper.rows, paper.collection, paper.disagreements) == (7, "langchain", 1)
    assert [e.id for e in paper.experiences] == ["paper-0", "paper-1", "paper-2", "paper-3"]
    assert [e.action for e in paper.experiences] == [
        Action.SLOWER,
        Action.SLOWER,  # the corrected response's decision, not the stored 1
        Action.IDLE,
        Action.FASTER,
    ]
    assert [e.kind for e in paper.experiences] == [
        ExperienceKind.SUCCESS,
        ExperienceKind.CORRECTION,
        ExperienceKind.SEED,
        ExperienceKind.SUCCESS,
    ]
    first, correction = paper.experiences[:2]
    assert first.key == first.scenario == f"{DESCRIPTION} (frame 0)"
    assert first.actions == ACTIONS and first.scene is None
    assert first.reasoning.startswith("- The car `912` ahead")
    assert first.reasoning.endswith("Final Answer: Deceleration\nFinal decision: 4")
    assert first.provenance.source == "import"
    assert first.provenance.note == (
        "DiLu paper memory chroma-embeddings.parquet, id paper-0; comments: no-mistake-direct"
    )
    assert correction.lesson == "Keep a safe distance before keeping speed behind a slower car."
    assert correction.provenance.note is not None
    assert "its action 1 (IDLE) differs from the response's decision" in correction.provenance.note
    assert len(paper.problems) == 3
    where = f"{paper.path} row"
    assert paper.problems[0] == f"{where} 5 (id paper-4): action is 7; expected an integer 0-4"
    assert paper.problems[1].startswith(f"{where} 6 (id paper-5): LLM_response ends with no")
    assert "Response to user:#### Deceleration" in paper.problems[1]
    assert paper.problems[2].startswith(f"{where} 7 (id paper-6): metadata is not JSON")
    assert all("\n" not in p for p in paper.problems)


def test_the_file_itself_can_be_passed(paper_folder: Path) -> None:
    paper = read_paper_memory(paper_folder / "chroma-embeddings.parquet")
    assert len(paper.experiences) == 4


def test_a_file_with_no_usable_row_is_refused_whole(pq: Any, tmp_path: Path) -> None:
    folder = write_folder(pq, tmp_path / "bad", BAD_ROWS)
    with pytest.raises(ConfigError, match="has no usable row; nothing imported") as info:
        read_paper_memory(folder)
    assert str(info.value).count("\n") == 3  # the headline, then one line per row


def test_files_of_another_shape_are_refused(pq: Any, tmp_path: Path) -> None:
    import pyarrow as pa

    with pytest.raises(ConfigError, match="holds no chroma-embeddings.parquet"):
        read_paper_memory(tmp_path)
    other = tmp_path / "other"
    other.mkdir()
    pq.write_table(pa.table({"id": ["a"], "text": ["b"]}), other / "chroma-embeddings.parquet")
    with pytest.raises(ConfigError, match="has no document, metadata column"):
        read_paper_memory(other)
    (other / "chroma-embeddings.parquet").write_text("not parquet")
    with pytest.raises(ConfigError, match="is not a readable parquet file"):
        read_paper_memory(other)


def test_several_collections_need_a_choice(pq: Any, tmp_path: Path) -> None:
    stray = dict(_row(9, _meta(SLOW_DOWN, 4)), collection_uuid="another-uuid")
    folder = write_folder(pq, tmp_path / "two", [*GOOD_ROWS, stray])
    with pytest.raises(ConfigError, match=r"2 collections \(langchain, another-uuid\)"):
        read_paper_memory(folder)
    assert len(read_paper_memory(folder, collection="langchain").experiences) == 4
    assert [e.id for e in read_paper_memory(folder, collection="another-uuid").experiences] == [
        "paper-9"
    ]
    with pytest.raises(ConfigError, match="has no collection 'nope'"):
        read_paper_memory(folder, collection="nope")


def test_import_dilu_re_embeds_into_a_text_store(
    paper_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    store = tmp_path / "paper-mem"
    code, out, err = run(capsys, "import-dilu", store, paper_folder, "--embedder", "hashing")
    assert code == 0
    assert "imported 4 of 7 rows" in out and "(collection langchain)" in out
    assert "(new store): 0 -> 4 stored, embedder hashing-bow-v1:512" in out
    assert "note: 1 row(s) stored an action other than their response's decision" in out
    skipped = [line for line in err.splitlines() if line.startswith("skipped ")]
    assert len(skipped) == 3 and "row 5 (id paper-4): action is 7" in skipped[0]
    memory = FaissMemoryStore.open(store)
    assert len(memory) == 4
    hit = memory.search(f"{DESCRIPTION} (frame 2)", 1)[0]
    assert hit.experience.id == "paper-2" and hit.score == pytest.approx(1.0)
    # Importing again replaces the same experiences (same ids) rather than adding copies.
    code, out, _ = run(capsys, "import-dilu", store, paper_folder)
    assert code == 0 and "4 -> 4 stored" in out


def test_import_dilu_refuses_scene_embedders_and_unusable_files_writing_nothing(
    pq: Any, paper_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    new = tmp_path / "new"
    code, _, err = run(capsys, "import-dilu", new, paper_folder, "--embedder", "scene")
    assert code == 2 and "--embedder scene recalls by scene (scene-features-v1)" in err
    assert "have no scene" in err and not new.exists()
    scene_store = tmp_path / "scene"
    run(capsys, "init", scene_store, "--empty")
    manifest = (scene_store / "MANIFEST.json").read_bytes()
    code, _, err = run(capsys, "import-dilu", scene_store, paper_folder)
    assert code == 2 and f"{scene_store} recalls by scene" in err
    assert (scene_store / "MANIFEST.json").read_bytes() == manifest
    unusable = write_folder(pq, tmp_path / "bad", BAD_ROWS)
    code, _, err = run(capsys, "import-dilu", new, unusable, "--embedder", "hashing")
    assert code == 2 and "nothing imported" in err and not new.exists()


def test_without_pyarrow_the_error_names_the_extra(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    with pytest.raises(MissingDependencyError, match=r"pip install 'dilu\[parquet\]'"):
        read_paper_memory(tmp_path)
