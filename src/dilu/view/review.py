"""Human review of the memories a ``dilu learn --mode staged`` run staged.

A person approves, rejects or edits each staged memory. The verdicts are kept in the
learning folder (``review-pending.json``, replaced atomically) until they are committed:
then every approved memory, with the reviewer and the time in its provenance, goes into
the agent's store in one save (one new generation), the decided memories leave the staged
store, and one line per verdict is appended to ``review.jsonl``. A commit interrupted
anywhere can be repeated: memories keep their ids, so storing one again replaces it.
"""

from __future__ import annotations

import contextlib
import threading
from datetime import datetime, timezone
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dilu._io import append_line, atomic_write, read_lines
from dilu.errors import ConfigError
from dilu.types import Action, Experience, ExperienceKind
from dilu.view.stores import EditConflict, MemoryEdit, StoreHandle, apply_edit, etag

__all__ = [
    "REVIEW_LOG",
    "REVIEW_PENDING",
    "CommitResult",
    "ReviewLogEntry",
    "StagedReview",
    "Verdict",
    "VerdictRecord",
]

REVIEW_PENDING = "review-pending.json"
"""The verdicts given but not committed yet, in the learning folder."""

REVIEW_LOG = "review.jsonl"
"""One line per committed verdict, in the learning folder."""

Verdict = Literal["approve", "reject"]
"""What a reviewer decided about a staged memory."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class VerdictRecord(_Model):
    """A verdict on one staged memory, not committed yet.

    Attributes:
        id: the staged memory.
        verdict: approve or reject.
        seen: the `etag` of the staged memory the reviewer judged.
        reviewer: who decided.
        decided_at: when (UTC).
        edit: the reviewer's changes, for an approval with edits.
    """

    id: str
    verdict: Verdict
    seen: str
    reviewer: str
    decided_at: datetime
    reasoning: str | None = None
    action: str | None = None
    lesson: str | None = None

    @property
    def edit(self) -> MemoryEdit | None:
        """The reviewer's changes, if they made any."""
        if self.reasoning is None or self.action is None:
            return None
        return MemoryEdit(self.reasoning, self.action, self.lesson or "")


class _Pending(_Model):
    verdicts: dict[str, VerdictRecord] = Field(default_factory=dict)


class ReviewLogEntry(_Model):
    """One committed verdict, as ``review.jsonl`` keeps it.

    Attributes:
        id: the memory.
        verdict: approve or reject.
        reviewer: who decided.
        decided_at: when they decided.
        committed_at: when the verdict was committed.
        kind: the memory's kind.
        action: the action it recommends (after any edit).
        edited: whether the reviewer changed it before approving.
        frame: the decision it was taken from.
        seed: the episode's seed.
    """

    id: str
    verdict: Verdict
    reviewer: str
    decided_at: datetime
    committed_at: datetime
    kind: ExperienceKind
    action: Action
    edited: bool = False
    frame: int | None = None
    seed: int | None = None


class CommitResult(_Model):
    """What a commit did.

    Attributes:
        approved: memories stored in the agent's store.
        rejected: memories dropped.
        generation: the agent's store's generation after the commit.
    """

    approved: int
    rejected: int
    generation: int | None


class StagedReview:
    """The review of a staged learning run.

    Args:
        folder: the ``dilu learn`` output folder (it keeps the pending verdicts and the log).
        staged: the staged store.
        target: the store approved memories go to (the run's ``--memory``).
    """

    def __init__(self, folder: Path, staged: StoreHandle, target: StoreHandle) -> None:
        self.folder = folder
        self.staged = staged
        self.target = target
        self._lock = threading.Lock()

    # ---------------------------------------------------------------- reading

    def pending(self) -> list[tuple[Experience, VerdictRecord | None]]:
        """Every staged memory with its verdict, if it has one yet."""
        verdicts = self._read().verdicts
        self.staged.refresh()
        return [(e, verdicts.get(e.id)) for e in self.staged.store]

    def log(self) -> list[ReviewLogEntry]:
        """The committed verdicts, oldest first."""
        path = self.folder / REVIEW_LOG
        entries = []
        for number, line in enumerate(read_lines(path), start=1):
            try:
                entries.append(ReviewLogEntry.model_validate_json(line))
            except ValidationError as exc:
                raise ConfigError(f"{path}, line {number}, is not a review record: {exc}") from exc
        return entries

    # ---------------------------------------------------------------- deciding

    def decide(
        self,
        experience_id: str,
        verdict: Verdict,
        *,
        seen: str,
        reviewer: str,
        edit: MemoryEdit | None = None,
    ) -> VerdictRecord:
        """Record a verdict on a staged memory (not committed yet).

        An approval with an edit is validated now, so a bad edit is refused before the
        commit.

        Raises:
            EditConflict: the staged memory changed since the reviewer saw it, or is gone.
            EditRejected: the edit fails validation.
        """
        if verdict not in ("approve", "reject"):
            raise ConfigError(f"a verdict is 'approve' or 'reject', got {verdict!r}")
        with self._lock:
            self.staged.refresh()
            current = self.staged.get(experience_id)
            if current is None:
                raise EditConflict("this staged memory is no longer in the staged store", None)
            if etag(current) != seen:
                raise EditConflict(
                    "this staged memory changed since you opened it (the learning run may "
                    "still be writing); look at it again",
                    current,
                )
            changed = edit is not None and edit != MemoryEdit.of(current)
            if changed and verdict == "approve":
                assert edit is not None
                apply_edit(current, edit, reviewer=reviewer)  # raises EditRejected
            record = VerdictRecord(
                id=experience_id,
                verdict=verdict,
                seen=seen,
                reviewer=reviewer,
                decided_at=datetime.now(timezone.utc),
                reasoning=edit.reasoning if changed and edit else None,
                action=edit.action if changed and edit else None,
                lesson=edit.lesson if changed and edit else None,
            )
            pending = self._read()
            pending.verdicts[experience_id] = record
            self._write(pending)
            return record

    def undo(self, experience_id: str) -> None:
        """Forget the uncommitted verdict on a memory."""
        with self._lock:
            pending = self._read()
            if pending.verdicts.pop(experience_id, None) is not None:
                self._write(pending)

    def commit(self) -> CommitResult:
        """Store the approved memories, drop the decided ones from the staged store, log it.

        Raises:
            EditConflict: a staged memory changed after its verdict, or a store changed on
                disk since it was loaded; nothing was committed.
            MemoryStoreError: saving failed; the stores are as they were saved before.
        """
        with self._lock:
            pending = self._read()
            if not pending.verdicts:
                return CommitResult(approved=0, rejected=0, generation=self.target.generation)
            for handle in (self.staged, self.target):
                before = handle.refresh()
                if before is not None:
                    raise EditConflict(
                        f"the {handle.ref.role} changed on disk (generation {before} -> "
                        f"{handle.generation}) since the page was loaded; nothing was committed. "
                        "Look at the review again and commit",
                        None,
                    )
            now = datetime.now(timezone.utc)
            approved: list[Experience] = []
            entries: list[ReviewLogEntry] = []
            for record in pending.verdicts.values():
                current = self.staged.get(record.id)
                if current is None:
                    continue  # committed before an interruption; its verdict is all that is left
                if etag(current) != record.seen:
                    raise EditConflict(
                        f"staged memory {record.id} changed after it was judged; judge it again "
                        "(nothing was committed)",
                        current,
                    )
                final = current
                if record.verdict == "approve":
                    final = apply_edit(
                        current,
                        record.edit or MemoryEdit.of(current),
                        reviewer=record.reviewer,
                        at=record.decided_at,
                    )
                    approved.append(final)
                entries.append(
                    ReviewLogEntry(
                        id=record.id,
                        verdict=record.verdict,
                        reviewer=record.reviewer,
                        decided_at=record.decided_at,
                        committed_at=now,
                        kind=final.kind,
                        action=final.action,
                        edited=record.edit is not None,
                        frame=final.provenance.frame,
                        seed=final.provenance.seed,
                    )
                )
            # The agent's store first: if the process dies before the staged store is
            # saved, the verdicts are still pending and a second commit stores the same ids
            # again (a line of the log may then appear twice; no memory is lost).
            if approved:
                self.target.replace_all(approved, remove=())
            self._append_log(entries)
            self.staged.replace_all([], remove=list(pending.verdicts))
            self._write(_Pending())
            return CommitResult(
                approved=len(approved),
                rejected=sum(e.verdict == "reject" for e in entries),
                generation=self.target.generation,
            )

    # ------------------------------------------------------------------ files

    def _read(self) -> _Pending:
        path = self.folder / REVIEW_PENDING
        if not path.is_file():
            return _Pending()
        try:
            return _Pending.model_validate_json(path.read_bytes())
        except ValidationError as exc:
            raise ConfigError(
                f"{path} is damaged ({exc.error_count()} errors); move it aside to start the "
                "review afresh"
            ) from exc

    def _write(self, pending: _Pending) -> None:
        path = self.folder / REVIEW_PENDING
        if not pending.verdicts:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            return
        with atomic_write(path) as f:
            f.write(pending.model_dump_json(indent=2).encode("utf-8") + b"\n")

    def _append_log(self, entries: list[ReviewLogEntry]) -> None:
        for entry in entries:
            append_line(self.folder / REVIEW_LOG, entry.model_dump_json())
