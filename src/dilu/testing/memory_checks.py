"""`check_memory_store`: the contract every `MemoryStore` must keep, runnable on any backend.

Our own stores pass it in our tests; run it on yours the same way::

    from dilu.testing import check_memory_store
    check_memory_store(lambda: MyStore(embedder=SceneEmbedder()))
"""

from __future__ import annotations

import random
from collections.abc import Callable
from datetime import datetime, timedelta, timezone

from dilu.config import PROTOCOL_SPEED_LEVELS
from dilu.describe.highway import HighwayDescriptor, actions_text
from dilu.errors import MemoryStoreError
from dilu.memory.base import MemoryStore
from dilu.types import (
    Action,
    Experience,
    ExperienceKind,
    Provenance,
    Recall,
    Scene,
    VehicleState,
)

__all__ = ["MemoryContractError", "check_memory_store", "sample_experiences"]


_EPOCH = datetime(2024, 1, 1, tzinfo=timezone.utc)


class MemoryContractError(AssertionError):
    """A memory store broke its contract; the message names the check and what was seen."""


def _expect(condition: bool, check: str, detail: str) -> None:
    if not condition:
        raise MemoryContractError(f"[{check}] {detail}")


def _scene(rng: random.Random, lanes: int) -> Scene:
    ego_lane = rng.randrange(lanes)
    ego = VehicleState(id=0, lane=ego_lane, x=200.0, y=4.0 * ego_lane, speed=rng.uniform(12, 30))
    others = []
    for i in range(rng.randint(2, 7)):
        lane = rng.randrange(lanes)
        x = 200.0 + rng.choice([-1, 1]) * rng.uniform(8, 90)
        others.append(
            VehicleState(id=i + 1, lane=lane, x=x, y=4.0 * lane, speed=rng.uniform(15, 28))
        )
    available = [Action.IDLE, Action.FASTER, Action.SLOWER]
    if ego_lane > 0:
        available.append(Action.LANE_LEFT)
    if ego_lane < lanes - 1:
        available.append(Action.LANE_RIGHT)
    level = rng.randrange(len(PROTOCOL_SPEED_LEVELS))
    return Scene(
        step=rng.randrange(30),
        time=float(rng.randrange(30)),
        lanes_count=lanes,
        ego=ego,
        others=others,
        available_actions=sorted(available),
        speed_levels=list(PROTOCOL_SPEED_LEVELS),
        ego_speed_level=level,
    )


def sample_experiences(n: int, seed: int = 0) -> list[Experience]:
    """Make ``n`` varied, distinct experiences with scenes and text keys, reproducibly.

    The same ``n`` and ``seed`` always give equal experiences (ids and timestamps
    included). They are made-up scenes (not simulator output) with arbitrary
    decisions: good for exercising a store, not for teaching an agent.
    """
    rng = random.Random(seed)
    descriptor = HighwayDescriptor()
    out: list[Experience] = []
    keys: set[str] = set()
    while len(out) < n:
        scene = _scene(rng, rng.choice([3, 4, 5]))
        text = descriptor.describe(scene)
        if text.key in keys:
            continue
        keys.add(text.key)
        action = rng.choice(scene.available_actions)
        out.append(
            Experience(
                id=f"sample-{seed}-{len(out)}",
                key=text.key,
                scenario=text.description,
                actions=actions_text(scene.available_actions),
                reasoning=f"Sample reasoning {len(out)}.\nFinal decision: {action.value}",
                action=action,
                kind=rng.choice(list(ExperienceKind)),
                scene=scene,
                provenance=Provenance(
                    source="teacher",
                    created_at=_EPOCH + timedelta(seconds=len(out)),
                    seed=seed,
                    frame=len(out),
                    note="sample",
                ),
            )
        )
    return out


def _ids(recalls: list[Recall]) -> list[str]:
    return [r.experience.id for r in recalls]


def check_memory_store(
    store_factory: Callable[[], MemoryStore],
    *,
    dedupes: bool = True,
    reopen: Callable[[MemoryStore], MemoryStore] | None = None,
) -> list[str]:
    """Run the memory-store contract on fresh stores from ``store_factory``.

    Checks: an empty store is empty; `add` returns ids in order and `get` and
    iteration give back equal experiences in insertion order; `search` finds an
    experience by its own key and scene first, returns at most ``k`` results sorted
    by score, honours ``min_score`` and ``k == 0``; adding an experience with a
    stored id replaces it in place; with ``dedupes``, a stored key updates instead
    of duplicating; `remove` (unless the store is append-only) forgets experiences
    for `get`, iteration and `search`; a key freed within a batch goes to the next
    experience that has it; and, given ``reopen``, a saved store comes back equal.

    Args:
        store_factory: returns a new, empty store each call.
        dedupes: whether the store updates on a repeated key (the default contract).
        reopen: saves a store and returns it reloaded from storage, for persistent
            stores (e.g. ``lambda s: (s.save(), FaissMemoryStore.open(s.path))[1]``).

    Returns:
        The names of the checks that ran (``remove`` is skipped for append-only stores).

    Raises:
        MemoryContractError: a check failed; the message says which and what was seen.
    """
    passed: list[str] = []
    samples = sample_experiences(12, seed=7)
    base, extra = samples[:8], samples[8:]

    store = store_factory()
    _expect(len(store) == 0, "empty", f"a new store has len {len(store)}")
    _expect(list(store) == [], "empty", "a new store iterates over experiences")
    _expect(
        store.search(base[0].key, 3, scene=base[0].scene) == [],
        "empty",
        "search on an empty store returned results",
    )
    passed.append("empty")

    ids = store.add(base)
    _expect(ids == [e.id for e in base], "add", f"add returned {ids}, not the experiences' ids")
    _expect(len(store) == len(base), "add", f"len is {len(store)} after adding {len(base)}")
    listed = list(store)
    _expect(
        [e.id for e in listed] == ids,
        "add",
        "iteration does not give the experiences in insertion order",
    )
    for original, back in zip(base, listed, strict=True):
        _expect(back == original, "add", f"experience {original.id} came back changed")
        _expect(store.get(original.id) == original, "add", f"get({original.id!r}) differs")
    _expect(store.get("no-such-id") is None, "add", "get of an unknown id is not None")
    _expect(store.add([]) == [], "add", "adding nothing returned ids")
    passed.append("add")

    for probe in base[:5]:
        found = store.search(probe.key, 3, scene=probe.scene)
        _expect(0 < len(found) <= 3, "search", f"k=3 returned {len(found)} results")
        _expect(all(isinstance(r, Recall) for r in found), "search", "results are not Recall")
        _expect(
            found[0].experience.id == probe.id,
            "search",
            f"searching with experience {probe.id}'s own key and scene ranked "
            f"{found[0].experience.id} first",
        )
        scores = [r.score for r in found]
        _expect(
            scores == sorted(scores, reverse=True), "search", f"scores not descending: {scores}"
        )
        _expect(found[0].experience == probe, "search", "the recalled experience differs")
    everything = store.search(base[0].key, 100, scene=base[0].scene)
    _expect(
        len(everything) == len(base),
        "search",
        f"k larger than the store returned {len(everything)} of {len(base)}",
    )
    _expect(len(set(_ids(everything))) == len(everything), "search", "a result repeats")
    _expect(store.search(base[0].key, 0, scene=base[0].scene) == [], "search", "k=0 gave results")
    passed.append("search")

    cut = (everything[1].score + everything[2].score) / 2
    above = store.search(base[0].key, 100, scene=base[0].scene, min_score=cut)
    _expect(
        _ids(above) == _ids(everything)[: len(above)] and all(r.score >= cut for r in above),
        "min_score",
        "min_score did not keep exactly the results scoring at least it",
    )
    _expect(len(above) >= 2, "min_score", "min_score dropped results above it")
    passed.append("min_score")

    changed = base[1].model_copy(update={"reasoning": "Updated.\nFinal decision: 1"})
    _expect(store.add([changed]) == [base[1].id], "update", "re-adding an id returned another id")
    _expect(len(store) == len(base), "update", "re-adding a stored id changed len")
    _expect(store.get(base[1].id) == changed, "update", "re-adding a stored id did not replace it")
    _expect(
        [e.id for e in store] == ids, "update", "an update moved the experience in iteration order"
    )
    passed.append("update")

    if dedupes:
        twin = extra[0].model_copy(update={"key": base[2].key, "scene": base[2].scene})
        got = store.add([twin])
        _expect(got == [base[2].id], "dedupe", f"a repeated key returned {got}, not the stored id")
        _expect(len(store) == len(base), "dedupe", "a repeated key added a second copy")
        stored = store.get(base[2].id)
        _expect(
            stored is not None and stored.reasoning == twin.reasoning,
            "dedupe",
            "a repeated key did not update the stored experience",
        )
        _expect(store.get(twin.id) is None, "dedupe", "the duplicate's own id is stored")
        passed.append("dedupe")

    try:
        removed = store.remove([base[3].id, "no-such-id"])
    except MemoryStoreError:
        removed = None  # append-only store: removal is optional
    if removed is not None:
        _expect(
            removed == 1, "remove", f"removing one stored and one unknown id returned {removed}"
        )
        _expect(len(store) == len(base) - 1, "remove", "len did not drop after remove")
        _expect(store.get(base[3].id) is None, "remove", "get still finds a removed experience")
        _expect(base[3].id not in [e.id for e in store], "remove", "iteration lists a removed one")
        hits = store.search(base[3].key, 100, scene=base[3].scene)
        _expect(base[3].id not in _ids(hits), "remove", "search still returns a removed experience")
        _expect(store.remove([base[3].id]) == 0, "remove", "removing twice removed something")
        passed.append("remove")

    # One batch moves a stored experience to a new key and gives its old key to a newcomer.
    moved = base[4].model_copy(update={"key": base[4].key + " | moved"})
    newcomer = extra[0].model_copy(
        update={"id": "newcomer", "key": base[4].key, "scene": base[4].scene}
    )
    size = len(store)
    got = store.add([moved, newcomer])
    _expect(got == [base[4].id, "newcomer"], "rekey", f"a re-keyed batch returned {got}")
    _expect(len(store) == size + 1, "rekey", "a freed key was not given to the newcomer")
    rekeyed = store.get(base[4].id)
    _expect(rekeyed is not None and rekeyed.key == moved.key, "rekey", "the moved key was lost")
    _expect(store.get("newcomer") == newcomer, "rekey", "the newcomer was not stored as given")
    passed.append("rekey")

    more = store.add(extra[1:])
    _expect(len(more) == len(extra) - 1, "add-more", "a second add returned the wrong ids")
    found = store.search(extra[1].key, 1, scene=extra[1].scene)
    _expect(_ids(found) == [extra[1].id], "add-more", "a later addition is not found by its key")
    passed.append("add-more")

    if reopen is not None:
        before = list(store)
        recalled = store.search(base[0].key, 5, scene=base[0].scene)
        again = reopen(store)
        after = list(again)
        _expect(after == before, "persist", "the reopened store holds different experiences")
        probe_again = again.search(base[0].key, 5, scene=base[0].scene)
        _expect(
            _ids(probe_again) == _ids(recalled),
            "persist",
            "the reopened store searches differently",
        )
        passed.append("persist")

    other = store_factory()
    _expect(len(other) == 0, "isolation", "a second store from the factory is not empty")
    passed.append("isolation")
    return passed
