"""The DiLu paper's own memory: experiences from the official repository's Chroma folder.

The official code (PJLab-ADG/DiLu) ships its memory as a Chroma 0.3 database saved
with DuckDB and parquet, e.g. ``memories/20_mem``. Its ``chroma-embeddings.parquet``
has one row per memory with the columns ``collection_uuid``, ``uuid``, ``embedding``
(1536 floats from OpenAI ada-002), ``document`` (the scene description) and ``id``,
and ``metadata``, a JSON object with ``human_question`` (the prompt's question),
``LLM_response`` (the reasoning), ``action`` (0-4) and ``comments``. A
``chroma-collections.parquet`` beside it names the collections (``uuid``, ``name``,
``metadata``). The ada vectors are not used: another embedder's vectors are not
comparable, so a store re-embeds the text. The pickles of its ``index/`` folder are
never opened.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dilu.decode import DECISION_PREFIX, FinalLineDecoder
from dilu.errors import ConfigError, MissingDependencyError
from dilu.types import Action, Experience, ExperienceKind, Provenance

__all__ = [
    "COLLECTIONS_FILE",
    "EMBEDDINGS_FILE",
    "PaperMemory",
    "PaperResponse",
    "parse_paper_response",
    "read_paper_memory",
]

EMBEDDINGS_FILE = "chroma-embeddings.parquet"
"""The file of a Chroma 0.3 folder that holds the memories."""

COLLECTIONS_FILE = "chroma-collections.parquet"
"""The file of a Chroma 0.3 folder that names its collections."""

DELIMITER = "####"
"""What the paper's prompts put before each part, and before the decision."""

_REQUIRED = ("id", "document", "metadata")
_PROBLEMS_SHOWN = 10

_KINDS = {
    "mistake-correction": ExperienceKind.CORRECTION,
    "no-mistake-direct": ExperienceKind.SUCCESS,
}
"""The ``comments`` the official code writes: reflection's corrections, sampled successes."""

_RESPONSE_TO_USER = re.compile(r"response\s+to\s+user\s*:?\s*\Z", re.IGNORECASE)
_ACTIONS_HEADING = re.compile(rf"{DELIMITER}\s*(?:your\s+)?available\s+actions\s*:", re.IGNORECASE)
_ACTIONS_END = re.compile(r"\n\s*You can stop reasoning", re.IGNORECASE)
_LESSON = re.compile(
    r"below is my self-reflection:\s*(?P<lesson>.*?)\s*"
    rf"{DELIMITER}\s*Corrected version of ChatGPT response",
    re.IGNORECASE | re.DOTALL,
)


@dataclass(frozen=True)
class PaperResponse:
    """A decision read from a response of the paper's agent.

    Attributes:
        action: the decided action.
        reasoning: the response with its decision line rewritten as
            ``Final decision: <id>``, the form `FinalLineDecoder` reads and the
            agent's prompts ask for.
    """

    action: Action
    reasoning: str


def parse_paper_response(text: str) -> PaperResponse | None:
    """Read the decision at the end of a response of the paper's agent.

    The paper's agent ends its answer with ``Response to user:#### 4`` and its code
    takes the integer after the last ``####``; so does this (only 0-4, with spaces,
    backticks, quotes or a full stop around it). A response without ``####`` is read
    by `FinalLineDecoder` (``Final decision: 4``, ``Final answer: SLOWER``; the
    paper's ``Final Answer: Deceleration`` names no dilu action). Anything else after the
    last ``####`` is no decision: the paper's code then asked the LLM once more for just
    the id, so such a reasoning does not lead to the action stored with it.

    Args:
        text: the response (``LLM_response`` in the paper's metadata).

    Returns:
        The action and the reasoning to keep, or ``None`` when no decision is readable.
    """
    cut = text.rfind(DELIMITER)
    if cut >= 0:
        tail = text[cut + len(DELIMITER) :].strip().strip("`*\"'. \t")
        if not re.fullmatch(r"[0-4]", tail):
            return None
        action = Action(int(tail))
        head = _RESPONSE_TO_USER.sub("", text[:cut].rstrip()).rstrip()
    else:
        parsed = FinalLineDecoder().parse(text, list(Action))
        if parsed is None:
            return None
        action, head = parsed, text.rstrip()
    decision = f"{DECISION_PREFIX} {action.value}"
    return PaperResponse(action=action, reasoning=f"{head}\n{decision}" if head else decision)


@dataclass
class PaperMemory:
    """What `read_paper_memory` made of a file.

    Attributes:
        path: the parquet file read.
        collection: the collection read, by name when the folder names it.
        rows: rows of that collection.
        experiences: one per usable row, in file order.
        problems: one line per row left out, saying which and why.
        disagreements: rows whose ``action`` differs from their response's decision
            (the official code stores a correction with the action it corrects); the
            response's decision is kept and the row's provenance note says so.
    """

    path: Path
    collection: str | None
    rows: int
    experiences: list[Experience] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    disagreements: int = 0


def _pyarrow() -> Any:
    try:
        import pyarrow.parquet as pq
    except ImportError as exc:
        raise MissingDependencyError("pyarrow", "parquet", "Reading the DiLu memory") from exc
    return pq


def _embeddings_file(path: Path) -> Path:
    if path.is_dir():
        found = path / EMBEDDINGS_FILE
        if not found.is_file():
            raise ConfigError(
                f"{path} holds no {EMBEDDINGS_FILE}; pass the official repository's "
                "memories/20_mem folder (a Chroma 0.3 database saved as parquet) or that file"
            )
        return found
    if not path.is_file():
        raise ConfigError(
            f"{path} does not exist; pass a Chroma 0.3 folder such as memories/20_mem"
        )
    return path


def _table(pq: Any, path: Path, columns: tuple[str, ...] | None = None) -> dict[str, list[Any]]:
    try:
        schema = pq.read_schema(path)
        names = [n for n in schema.names if columns is None or n in columns]
        table = pq.read_table(path, columns=names)
    except (OSError, ValueError) as exc:
        # pyarrow's ArrowInvalid is a ValueError; a missing or unreadable file an OSError.
        raise ConfigError(f"{path} is not a readable parquet file: {exc}") from None
    return {name: table.column(name).to_pylist() for name in names}


def _collection_names(pq: Any, embeddings: Path) -> dict[str, str]:
    """Collection uuid -> name, from the ``chroma-collections.parquet`` beside, if any."""
    path = embeddings.with_name(COLLECTIONS_FILE)
    if not path.is_file():
        return {}
    data = _table(pq, path, ("uuid", "name"))
    if "uuid" not in data or "name" not in data:
        return {}
    return {str(u): str(n) for u, n in zip(data["uuid"], data["name"], strict=True)}


def _select_collection(
    data: dict[str, list[Any]], names: dict[str, str], wanted: str | None, where: Path
) -> tuple[list[int], str | None]:
    """The row numbers of one collection, and its name (or uuid)."""
    uuids = [str(u) if u is not None else "" for u in data.get("collection_uuid", [])]
    count = len(data["id"])
    if not uuids:
        if wanted is not None:
            raise ConfigError(f"{where} has no collection_uuid column; drop --collection")
        return list(range(count)), None
    present = list(dict.fromkeys(uuids))
    label = {u: names.get(u, u) for u in present}
    if wanted is None:
        if len(present) > 1:
            listed = ", ".join(label[u] for u in present)
            raise ConfigError(
                f"{where} holds {len(present)} collections ({listed}); choose one with "
                "--collection NAME"
            )
        chosen = present[0] if present else None
    else:
        matches = [u for u in present if wanted in (u, label[u])]
        if not matches:
            listed = ", ".join(label[u] for u in present) or "none"
            raise ConfigError(f"{where} has no collection {wanted!r}; it has: {listed}")
        chosen = matches[0]
    rows = [i for i, u in enumerate(uuids) if u == chosen]
    return rows, (label[chosen] if chosen is not None else None)


def _action(value: Any) -> Action | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, int) or (isinstance(value, float) and value.is_integer()):
        number = int(value)
    elif isinstance(value, str) and value.strip().isdigit():
        number = int(value.strip())
    else:
        return None
    return Action(number) if 0 <= number <= 4 else None


def _actions_text(question: str) -> str:
    """The available-actions part of the paper's question, or ``""``."""
    headings = list(_ACTIONS_HEADING.finditer(question))
    if not headings:
        return ""
    rest = question[headings[-1].end() :]
    end = _ACTIONS_END.search(rest)
    return (rest[: end.start()] if end else rest).strip()


def _short(text: str, limit: int = 40) -> str:
    flat = " ".join(text.split())
    return repr(flat if len(flat) <= limit else "..." + flat[-limit:])


def _experience(
    record_id: str, document: Any, metadata: Any, source: str
) -> tuple[Experience | None, str | None, bool]:
    """The row's experience, or why it is left out; and whether its action disagreed."""
    if not isinstance(document, str) or not document.strip():
        return None, "no scene description (document is empty)", False
    if isinstance(metadata, str):
        try:
            metadata = json.loads(metadata)
        except json.JSONDecodeError as exc:
            return None, f"metadata is not JSON ({exc})", False
    if not isinstance(metadata, dict):
        return None, "metadata is not a JSON object", False
    response = metadata.get("LLM_response")
    if not isinstance(response, str) or not response.strip():
        return None, "metadata has no LLM_response", False
    stored = _action(metadata.get("action"))
    if stored is None:
        return None, f"action is {metadata.get('action')!r}; expected an integer 0-4", False
    parsed = parse_paper_response(response)
    if parsed is None:
        return (
            None,
            f"LLM_response ends with no decision (expected 'Response to user:#### <0-4>' "
            f"or 'Final decision: <id>'): {_short(response)}",
            False,
        )
    question = metadata.get("human_question")
    comments = metadata.get("comments")
    comments = comments.strip() if isinstance(comments, str) else ""
    kind = _KINDS.get(comments, ExperienceKind.SEED)
    lesson = None
    if kind is ExperienceKind.CORRECTION:
        found = _LESSON.search(response)
        lesson = (found.group("lesson").strip() or None) if found else None
    note = f"DiLu paper memory {source}, id {record_id}; comments: {comments or 'none'}"
    disagrees = stored is not parsed.action
    if disagrees:
        note += (
            f"; its action {stored.value} ({stored.name}) differs from the response's "
            f"decision, which is kept"
        )
    experience = Experience(
        id=record_id,
        key=document.strip(),
        scenario=document.strip(),
        actions=_actions_text(question) if isinstance(question, str) else "",
        reasoning=parsed.reasoning,
        action=parsed.action,
        kind=kind,
        lesson=lesson,
        provenance=Provenance(source="import", note=note),
    )
    return experience, None, disagrees


def read_paper_memory(path: str | Path, *, collection: str | None = None) -> PaperMemory:
    """Read the DiLu paper's memory from a Chroma 0.3 parquet folder or file.

    Each usable row becomes an `Experience` without a scene (the paper kept none):
    the scene description is its key and scenario, the available actions come from
    the question, the reasoning is the response with its decision line in dilu's form
    (`parse_paper_response`), and the kind follows ``comments`` (``mistake-correction``:
    a correction, with the reflection's lesson; ``no-mistake-direct``: a success;
    anything else: a seed). Provenance is ``import`` with a note naming the file, the
    original id and the comments. Rows that cannot be used are listed in
    `PaperMemory.problems`, one line each.

    Args:
        path: the folder (e.g. ``memories/20_mem``) or its ``chroma-embeddings.parquet``.
        collection: the collection to read, by name or uuid, when the file holds several.

    Raises:
        ConfigError: the file is missing, not parquet, lacks a needed column, holds
            several collections and none was chosen, or has no usable row at all (the
            message lists the problems).
        MissingDependencyError: pyarrow is not installed (the ``parquet`` extra).
    """
    pq = _pyarrow()
    source = _embeddings_file(Path(path).expanduser())
    data = _table(pq, source, ("collection_uuid", *_REQUIRED))
    missing = [c for c in _REQUIRED if c not in data]
    if missing:
        raise ConfigError(
            f"{source} has no {', '.join(missing)} column; expected a Chroma 0.3 "
            f"{EMBEDDINGS_FILE} (columns collection_uuid, uuid, embedding, document, id, "
            "metadata)"
        )
    rows, name = _select_collection(data, _collection_names(pq, source), collection, source)
    result = PaperMemory(path=source, collection=name, rows=len(rows))
    seen: set[str] = set()
    for number in rows:
        raw_id = data["id"][number]
        record_id = str(raw_id).strip() if raw_id is not None else ""
        where = f"{source} row {number + 1}" + (f" (id {record_id})" if record_id else "")
        if not record_id:
            result.problems.append(f"{where}: no id")
            continue
        if record_id in seen:
            result.problems.append(f"{where}: the id is repeated; the first row is kept")
            continue
        experience, problem, disagrees = _experience(
            record_id, data["document"][number], data["metadata"][number], source.name
        )
        if experience is None:
            result.problems.append(f"{where}: {problem}")
            continue
        seen.add(record_id)
        result.experiences.append(experience)
        result.disagreements += disagrees
    if not result.experiences:
        shown = result.problems[:_PROBLEMS_SHOWN]
        if len(result.problems) > _PROBLEMS_SHOWN:
            shown.append(f"... and {len(result.problems) - _PROBLEMS_SHOWN} more")
        what = "holds no rows" if not rows else "has no usable row"
        raise ConfigError("\n".join([f"{source} {what}; nothing imported", *shown]))
    return result
