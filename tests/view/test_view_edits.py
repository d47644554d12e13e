"""Editing and reviewing memories: validation, conflicts, and the atomic commit of a review."""

from __future__ import annotations

from pathlib import Path

import pytest

from dilu.memory.faiss_store import FaissMemoryStore
from dilu.types import Action
from dilu.view.folder import ServedFolder, StoreRef
from dilu.view.review import REVIEW_LOG, REVIEW_PENDING, StagedReview
from dilu.view.stores import (
    EditConflict,
    EditRejected,
    MemoryEdit,
    MemoryFilter,
    StoreHandle,
    apply_edit,
    available_actions,
    etag,
)


def _handle(path: Path) -> StoreHandle:
    return StoreHandle(StoreRef("memory", path, "test store"))


def _first(handle: StoreHandle):
    return next(iter(handle.store))


def test_an_edit_must_name_an_available_action_and_end_in_it(copy):
    handle = _handle(copy["memory"])
    exp = _first(handle)
    allowed = available_actions(exp)
    assert allowed == exp.scene.available_actions
    missing = next(a for a in Action if a not in allowed) if len(allowed) < 5 else None
    if missing is not None:
        with pytest.raises(EditRejected) as err:
            apply_edit(
                exp, MemoryEdit(f"Go.\nFinal decision: {missing.value}", missing.name), reviewer="r"
            )
        assert "not available in this scene" in err.value.errors["action"]
    with pytest.raises(EditRejected) as err:
        apply_edit(exp, MemoryEdit("   ", "IDLE"), reviewer="r")
    assert "the reasoning is empty" in err.value.errors["reasoning"]
    with pytest.raises(EditRejected) as err:
        apply_edit(exp, MemoryEdit("I slow down.", "SLOWER"), reviewer="r")
    assert "must end in its decision" in err.value.errors["reasoning"]
    with pytest.raises(EditRejected) as err:
        apply_edit(exp, MemoryEdit("I slow down.\nFinal decision: 1", "SLOWER"), reviewer="r")
    assert "concludes IDLE but the action is SLOWER" in err.value.errors["reasoning"]
    with pytest.raises(EditRejected) as err:
        apply_edit(exp, MemoryEdit("x\nFinal decision: 1", "FLY"), reviewer="r")
    assert "is not an action" in err.value.errors["action"]
    edited = apply_edit(
        exp, MemoryEdit("Slow car ahead.\nFinal decision: 4", "4", " mind the gap "), reviewer="ann"
    )
    assert edited.action is Action.SLOWER and edited.lesson == "mind the gap"
    assert edited.provenance.reviewed_by == "ann" and edited.provenance.reviewed_at is not None
    assert edited.id == exp.id and edited.key == exp.key


def test_available_actions_without_a_scene_come_from_the_question_text(copy):
    exp = _first(_handle(copy["memory"])).model_copy(
        update={"scene": None, "actions": "1 IDLE, 4 SLOWER"}
    )
    assert available_actions(exp) == [Action.IDLE, Action.SLOWER]
    bare = exp.model_copy(update={"actions": ""})
    assert available_actions(bare) == list(Action)


def test_update_saves_and_survives_reopening(copy):
    handle = _handle(copy["memory"])
    exp = _first(handle)
    before = handle.generation
    handle.update(
        exp.id,
        MemoryEdit("Clear road.\nFinal decision: 1", "IDLE", "stay calm"),
        seen=etag(exp),
        reviewer="bo",
    )
    assert handle.generation == before + 1
    again = FaissMemoryStore.open(copy["memory"]).get(exp.id)
    assert again.reasoning == "Clear road.\nFinal decision: 1" and again.lesson == "stay calm"
    assert again.provenance.reviewed_by == "bo"


def test_two_edits_of_one_memory_and_a_store_changed_on_disk_are_refused(copy):
    one, other = _handle(copy["memory"]), _handle(copy["memory"])
    exp = _first(one)
    seen = etag(exp)
    assert _first(other).id == exp.id
    one.update(exp.id, MemoryEdit("First.\nFinal decision: 1", "IDLE"), seen=seen, reviewer="a")
    # The second editor's store is now stale on disk...
    with pytest.raises(EditConflict, match="store on disk changed"):
        other.update(
            exp.id, MemoryEdit("Second.\nFinal decision: 4", "SLOWER"), seen=seen, reviewer="b"
        )
    # ...and after reloading, its view of the memory is stale.
    with pytest.raises(EditConflict, match="changed by another edit") as err:
        other.update(
            exp.id, MemoryEdit("Second.\nFinal decision: 4", "SLOWER"), seen=seen, reviewer="b"
        )
    assert (
        err.value.current is not None and err.value.current.reasoning == "First.\nFinal decision: 1"
    )
    assert (
        FaissMemoryStore.open(copy["memory"]).get(exp.id).reasoning == "First.\nFinal decision: 1"
    )


def test_delete_checks_the_version_too(copy):
    handle = _handle(copy["memory"])
    exp = _first(handle)
    with pytest.raises(EditConflict):
        handle.delete(exp.id, seen="stale")
    handle.delete(exp.id, seen=etag(exp))
    assert FaissMemoryStore.open(copy["memory"]).get(exp.id) is None
    with pytest.raises(EditConflict, match="deleted meanwhile"):
        handle.delete(exp.id, seen=etag(exp))


def test_seed_experiences_are_read_only():
    handle = StoreHandle(StoreRef("memory", None, "seeds", editable=False))
    exp = _first(handle)
    with pytest.raises(EditConflict, match="read-only"):
        handle.update(exp.id, MemoryEdit.of(exp), seen=etag(exp), reviewer="r")


def test_filters(copy):
    handle = _handle(copy["memory"])
    shown, total = handle.find(MemoryFilter(action="SLOWER"), 100)
    assert total == len(shown) > 0 and all(e.action is Action.SLOWER for e in shown)
    shown, total = handle.find(MemoryFilter(text="final decision", kind="seed"), 2)
    assert len(shown) == 2 and total == 5
    assert handle.find(MemoryFilter(reviewed="yes"), 10)[1] == 0
    assert handle.values()["kind"] == ["seed"]


def _review(copy) -> StagedReview:
    folder = ServedFolder(copy["learn"])
    return StagedReview(
        folder.root, StoreHandle(folder.stores["staged"]), StoreHandle(folder.stores["memory"])
    )


def test_review_commit_stores_approved_memories_with_the_reviewer(copy):
    review = _review(copy)
    items = review.pending()
    assert len(items) >= 2, "the staged learning run should have staged memories"
    (keep, _), (drop, _) = items[0], items[1]
    with pytest.raises(EditRejected):
        review.decide(
            keep.id,
            "approve",
            seen=etag(keep),
            reviewer="cy",
            edit=MemoryEdit("", keep.action.name),
        )
    with pytest.raises(EditConflict):
        review.decide(keep.id, "approve", seen="stale", reviewer="cy")
    edit = MemoryEdit(
        f"Edited by a person.\nFinal decision: {keep.action.value}", keep.action.name, "a lesson"
    )
    review.decide(keep.id, "approve", seen=etag(keep), reviewer="cy", edit=edit)
    review.decide(drop.id, "reject", seen=etag(drop), reviewer="cy")
    assert (copy["learn"] / REVIEW_PENDING).is_file()
    # A fresh review object (a restarted server) still has the verdicts.
    review = _review(copy)
    assert {v.verdict for _, v in review.pending() if v} == {"approve", "reject"}
    target_size = len(
        FaissMemoryStore.open(
            copy["learn-memory"] if "learn-memory" in copy else copy["root"] / "learn-memory"
        )
    )
    result = review.commit()
    assert (result.approved, result.rejected) == (1, 1)
    target = FaissMemoryStore.open(copy["root"] / "learn-memory")
    assert len(target) == target_size + 1
    stored = target.get(keep.id)
    assert stored.reasoning.startswith("Edited by a person") and stored.lesson == "a lesson"
    assert stored.provenance.reviewed_by == "cy" and stored.provenance.reviewed_at is not None
    staged = FaissMemoryStore.open(copy["root"] / "staged")
    assert staged.get(keep.id) is None and staged.get(drop.id) is None
    assert not (copy["learn"] / REVIEW_PENDING).exists()
    log = review.log()
    assert [(e.id, e.verdict, e.edited) for e in log] == [
        (keep.id, "approve", True),
        (drop.id, "reject", False),
    ]
    assert (copy["learn"] / REVIEW_LOG).is_file()


def test_review_commit_refuses_a_store_changed_on_disk(copy):
    review = _review(copy)
    (exp, _) = review.pending()[0]
    review.decide(exp.id, "approve", seen=etag(exp), reviewer="d")
    assert review.target.generation is not None  # the view has loaded the store
    outside = FaissMemoryStore.open(copy["root"] / "learn-memory")
    outside.remove([next(iter(outside)).id])
    outside.save()
    with pytest.raises(EditConflict, match="changed on disk"):
        review.commit()
    assert FaissMemoryStore.open(copy["root"] / "learn-memory").get(exp.id) is None
    assert (copy["learn"] / REVIEW_PENDING).is_file(), "the verdicts are kept"
    assert review.commit().approved == 1


def _save_from_another_program_first(handle: StoreHandle, monkeypatch, folder: Path) -> str:
    """Make the next save of ``handle``'s store find that another program saved just before.

    The race the checks before a save cannot see: the other save lands after them.
    Returns the id of the memory the other program removed.
    """
    store = handle.store
    original = store.save
    removed = next(iter(store)).id

    def racing(*args, **kwargs):
        outside = FaissMemoryStore.open(folder)
        outside.remove([removed])
        outside.save()
        monkeypatch.setattr(store, "save", original)
        return original(*args, **kwargs)

    monkeypatch.setattr(store, "save", racing)
    return removed


def test_a_save_by_another_program_after_the_checks_is_not_overwritten(copy, monkeypatch):
    handle = _handle(copy["memory"])
    exp = list(handle.store)[1]
    removed = _save_from_another_program_first(handle, monkeypatch, copy["memory"])
    with pytest.raises(EditConflict, match="store on disk changed") as err:
        handle.update(
            exp.id, MemoryEdit("Mine.\nFinal decision: 1", "IDLE"), seen=etag(exp), reviewer="a"
        )
    assert err.value.current is not None and err.value.current.reasoning == exp.reasoning
    on_disk = FaissMemoryStore.open(copy["memory"])
    assert on_disk.get(removed) is None, "the other program's change is kept"
    assert on_disk.get(exp.id).reasoning == exp.reasoning, "the edit was not saved"
    # The view has reloaded: the edit, made again, is saved on top of the other change.
    assert handle.get(removed) is None
    handle.update(
        exp.id, MemoryEdit("Mine.\nFinal decision: 1", "IDLE"), seen=etag(exp), reviewer="a"
    )
    on_disk = FaissMemoryStore.open(copy["memory"])
    assert on_disk.get(exp.id).reasoning == "Mine.\nFinal decision: 1"
    assert on_disk.get(removed) is None
