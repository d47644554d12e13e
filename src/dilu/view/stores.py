"""Reading and changing a memory store from the view, safely against concurrent changes.

An edit is checked twice before it is saved. The memory must be as the person saw it
(its `etag`, a hash of the stored record, travels in the form), and the store on disk
must still be the generation the view loaded (`MANIFEST.json`'s ``generation``): a change
made meanwhile by another program or another tab is reported, and nothing is
overwritten. The edit itself passes the same checks the reflectors apply to a new
correction: the action is one of the scene's available actions (`Action.from_label`) and
the reasoning ends in that decision (`FinalLineDecoder`).
"""

from __future__ import annotations

import hashlib
import re
import threading
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import TYPE_CHECKING

from dilu.decode import DECISION_PREFIX, FinalLineDecoder
from dilu.errors import DiLuError, MemoryChangedError, MemoryStoreError
from dilu.types import Action, Experience, Recall, Scene
from dilu.view.folder import StoreRef

if TYPE_CHECKING:
    from dilu.memory.faiss_store import FaissMemoryStore

__all__ = [
    "EditConflict",
    "EditRejected",
    "MemoryEdit",
    "MemoryFilter",
    "StoreHandle",
    "apply_edit",
    "available_actions",
    "etag",
]


class EditRejected(DiLuError):
    """An edit that fails validation; nothing was changed.

    Attributes:
        errors: a message per form field (``reasoning``, ``action``, ``lesson``).
    """

    def __init__(self, errors: dict[str, str]) -> None:
        self.errors = dict(errors)
        super().__init__("; ".join(errors.values()))


class EditConflict(DiLuError):
    """The memory or its store changed since the page was loaded; nothing was changed.

    Attributes:
        current: the memory as it is stored now (``None`` when it was deleted).
    """

    def __init__(self, message: str, current: Experience | None) -> None:
        self.current = current
        super().__init__(message)


@dataclass(frozen=True)
class MemoryEdit:
    """What a person may change in a memory.

    Attributes:
        reasoning: the step-by-step reasoning, ending in the decision line.
        action: the decision, as an action name or id (``SLOWER`` or ``4``).
        lesson: the lesson for the future; empty for none.
    """

    reasoning: str
    action: str
    lesson: str = ""

    @classmethod
    def of(cls, experience: Experience) -> MemoryEdit:
        """The edit that leaves ``experience`` as it is (a form's starting values)."""
        return cls(experience.reasoning, experience.action.name, experience.lesson or "")


@dataclass(frozen=True)
class MemoryFilter:
    """Which memories a list shows.

    Attributes:
        text: words that must all appear in the key, scenario, reasoning or lesson.
        kind: only this kind (``seed``, ``success``, ``correction``).
        action: only memories deciding this action (its name).
        source: only this provenance source (``reflection``, ``episode``...).
        reviewed: ``yes``: only memories a person reviewed; ``no``: only the others.
    """

    text: str = ""
    kind: str = ""
    action: str = ""
    source: str = ""
    reviewed: str = ""

    def matches(self, e: Experience) -> bool:
        """Whether ``e`` passes every condition set."""
        if self.kind and e.kind.value != self.kind:
            return False
        if self.action and e.action.name != self.action:
            return False
        if self.source and e.provenance.source != self.source:
            return False
        if self.reviewed:
            done = e.provenance.reviewed_by is not None
            if done != (self.reviewed == "yes"):
                return False
        if self.text:
            haystack = " ".join((e.key, e.scenario, e.reasoning, e.lesson or "", e.id)).lower()
            return all(word in haystack for word in self.text.lower().split())
        return True


def etag(experience: Experience) -> str:
    """A short hash of the stored record: it changes whenever anything in the memory does."""
    return hashlib.sha256(experience.model_dump_json().encode("utf-8")).hexdigest()[:16]


_LISTED_ACTION = re.compile(r"\b([0-4])\s+(LANE_LEFT|IDLE|LANE_RIGHT|FASTER|SLOWER)\b")


def available_actions(experience: Experience) -> list[Action]:
    """The actions that were available in the memory's scene.

    From the stored scene when there is one, else from the available-actions text of its
    question (``"0 LANE_LEFT: ..."`` lines or ``"0 LANE_LEFT, 1 IDLE"``), else every action.
    """
    if experience.scene is not None:
        return list(experience.scene.available_actions)
    listed = {Action(int(m.group(1))) for m in _LISTED_ACTION.finditer(experience.actions or "")}
    return sorted(listed) if listed else list(Action)


def apply_edit(
    experience: Experience, edit: MemoryEdit, *, reviewer: str, at: datetime | None = None
) -> Experience:
    """``experience`` with ``edit`` applied and the reviewer and time in its provenance.

    Raises:
        EditRejected: the reasoning is empty or does not end in the decision, or the
            action is unknown or was not available in the memory's scene.
    """
    errors: dict[str, str] = {}
    reasoning = edit.reasoning.strip().replace("\r\n", "\n")
    action: Action | None = None
    try:
        action = Action.from_label(edit.action)
    except ValueError as exc:
        errors["action"] = str(exc)
    available = available_actions(experience)
    if action is not None and action not in available:
        errors["action"] = (
            f"{action.name} was not available in this scene; choose one of "
            f"{', '.join(a.name for a in available)}"
        )
    if not reasoning:
        errors["reasoning"] = (
            "the reasoning is empty: write the step-by-step reasoning, ending in a line "
            f"'{DECISION_PREFIX} <action id>'"
        )
    elif action is not None and "action" not in errors:
        stated = FinalLineDecoder().parse(reasoning, list(Action))
        if stated is None:
            errors["reasoning"] = (
                "the reasoning must end in its decision: finish it with the line "
                f"'{DECISION_PREFIX} {action.value}' ({action.name})"
            )
        elif stated is not action:
            errors["reasoning"] = (
                f"the reasoning concludes {stated.name} but the action is {action.name}; "
                "make them agree"
            )
    if errors:
        raise EditRejected(errors)
    assert action is not None
    provenance = experience.provenance.model_copy(
        update={"reviewed_by": reviewer, "reviewed_at": at or datetime.now(timezone.utc)}
    )
    updated = experience.model_copy(
        update={
            "reasoning": reasoning,
            "action": action,
            "lesson": edit.lesson.strip() or None,
            "provenance": provenance,
        }
    )
    # Validate the whole record again, as reading it back from the store will.
    return Experience.model_validate(updated.model_dump())


@dataclass
class StoreHandle:
    """One memory store the view shows, opened on first use and reopened when it changes on disk.

    Args:
        ref: which store.
    """

    ref: StoreRef
    _store: FaissMemoryStore | None = field(default=None, init=False, repr=False)
    _loaded: int | None = field(default=None, init=False, repr=False)
    _lock: threading.RLock = field(default_factory=threading.RLock, init=False, repr=False)

    @property
    def name(self) -> str:
        """The store's name in page addresses."""
        return self.ref.name

    @property
    def store(self) -> FaissMemoryStore:
        """The open store (opened now if it is not yet)."""
        with self._lock:
            if self._store is None:
                self._store = self._open()
            return self._store

    def _open(self) -> FaissMemoryStore:
        from dilu.memory import load_seed_experiences
        from dilu.memory.faiss_store import FaissMemoryStore

        if self.ref.path is None:
            store = FaissMemoryStore()
            store.add(load_seed_experiences())
            self._loaded = None
            return store
        store = FaissMemoryStore.open(self.ref.path)
        self._loaded = store.stats().generation
        return store

    def disk_generation(self) -> int | None:
        """The generation ``MANIFEST.json`` names now (``None`` for the seed experiences)."""
        from dilu.memory.faiss_layout import read_manifest

        if self.ref.path is None:
            return None
        return read_manifest(self.ref.path).generation

    @property
    def generation(self) -> int | None:
        """The generation the view has loaded."""
        with self._lock:
            self.store  # noqa: B018 - opens the store, which sets the loaded generation
            return self._loaded

    def refresh(self) -> int | None:
        """Reopen the store if it changed on disk; return the generation it was at before, if so."""
        with self._lock:
            if self._store is None or self.ref.path is None:
                return None
            on_disk = self.disk_generation()
            if on_disk == self._loaded:
                return None
            before = self._loaded
            self._store = self._open()
            return before

    # ---------------------------------------------------------------- reading

    def get(self, experience_id: str) -> Experience | None:
        """The memory with this id, or ``None``."""
        with self._lock:
            return self.store.get(experience_id)

    def find(self, where: MemoryFilter, limit: int) -> tuple[list[Experience], int]:
        """Up to ``limit`` memories that pass ``where``, in store order, and how many pass."""
        with self._lock:
            shown: list[Experience] = []
            total = 0
            for experience in self.store:
                if where.matches(experience):
                    total += 1
                    if len(shown) < limit:
                        shown.append(experience)
            return shown, total

    def values(self) -> dict[str, list[str]]:
        """The kinds, actions and provenance sources present, for filter menus."""
        with self._lock:
            kinds, actions, sources = set(), set(), set()
            for e in self.store:
                kinds.add(e.kind.value)
                actions.add(e.action.name)
                sources.add(e.provenance.source)
        order = {a.name: a.value for a in Action}
        return {
            "kind": sorted(kinds),
            "action": sorted(actions, key=order.__getitem__),
            "source": sorted(sources),
        }

    def searches_text(self) -> bool:
        """Whether the store's embedder can embed a text query (scene embedders cannot)."""
        from dilu.memory.embedders import SceneEmbedder

        return not isinstance(self.store.embedder, SceneEmbedder)

    def search(self, key: str, k: int, scene: Scene | None = None) -> list[Recall]:
        """The ``k`` memories most similar to a key text (and scene), most similar first.

        Raises:
            MemoryStoreError: the embedder needs a scene and none was given.
        """
        with self._lock:
            return self.store.search(key, k, scene=scene)

    # --------------------------------------------------------------- changing

    def _check(self, experience_id: str, seen: str) -> Experience:
        """The stored memory, if neither it nor the store changed since the form was made."""
        if not self.ref.editable:
            raise EditConflict(
                "these are the shipped seed experiences, which are read-only; copy them into "
                "a store of your own with 'dilu memory init DIR' and view that",
                self.store.get(experience_id),
            )
        before = self.refresh()
        if before is not None:
            raise self._changed_on_disk(experience_id, f" (generation {before} -> {self._loaded})")
        current = self.store.get(experience_id)
        if current is None:
            raise EditConflict("this memory was deleted meanwhile; nothing was saved", None)
        if etag(current) != seen:
            raise EditConflict(
                "this memory was changed by another edit since you opened it, so nothing was "
                "saved. Its stored version is shown; your text is kept in the form: check it "
                "and save again",
                current,
            )
        return current

    def _changed_on_disk(self, experience_id: str, how: str = "") -> EditConflict:
        return EditConflict(
            f"the store on disk changed{how} since this page was loaded, so nothing was "
            "saved. The memory as it is stored now is shown; your text is kept in the form: "
            "check it and save again",
            self.store.get(experience_id),
        )

    def update(
        self, experience_id: str, edit: MemoryEdit, *, seen: str, reviewer: str
    ) -> Experience:
        """Apply ``edit`` to the memory and save the store.

        Args:
            experience_id: the memory.
            edit: the new reasoning, action and lesson.
            seen: the `etag` of the memory as the person saw it.
            reviewer: who made the edit (recorded in the provenance).

        Raises:
            EditConflict: the memory or the store changed meanwhile.
            EditRejected: the edit fails validation.
            MemoryStoreError: saving failed (the saved store is unchanged).
        """
        with self._lock:
            current = self._check(experience_id, seen)
            updated = apply_edit(current, edit, reviewer=reviewer)
            try:
                self._save([updated], remove=())
            except MemoryChangedError:
                # Another program saved between the check and this save: reloaded.
                raise self._changed_on_disk(experience_id) from None
            return updated

    def delete(self, experience_id: str, *, seen: str) -> None:
        """Delete the memory and save the store.

        Raises:
            EditConflict: the memory or the store changed meanwhile.
            MemoryStoreError: saving failed.
        """
        with self._lock:
            self._check(experience_id, seen)
            try:
                self._save([], remove=[experience_id])
            except MemoryChangedError:
                raise self._changed_on_disk(experience_id) from None

    def _save(self, add: list[Experience], remove: Iterable[str]) -> None:
        store = self.store
        removing = list(remove)
        try:
            if removing:
                store.remove(removing)
            if add:
                store.add(add)
            # Only onto the generation the checks saw: another program's save in between
            # is refused under the folder's lock instead of overwritten.
            store.save(if_unchanged=True)
        except MemoryStoreError:
            # Drop the unsaved change so the view shows what is on disk.
            self._store = self._open()
            raise
        self._loaded = store.stats().generation

    def replace_all(self, add: list[Experience], remove: Iterable[str]) -> None:
        """Add and remove memories in one save (one new generation), without the form checks.

        The save goes only onto the generation the view loaded, so nothing another
        program saved meanwhile is overwritten.

        Raises:
            MemoryChangedError: another program saved the store since the view loaded it;
                nothing was saved and the view has reloaded the store.
            MemoryStoreError: saving failed (the saved store is unchanged).
        """
        with self._lock:
            self._save(add, remove)
