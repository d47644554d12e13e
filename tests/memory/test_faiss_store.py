import numpy as np
import pytest

from dilu.errors import ConfigError, MemoryChangedError, MemoryMismatchError, MemoryStoreError
from dilu.memory import load_seed_experiences
from dilu.memory.embedders import HashingEmbedder, SceneEmbedder
from dilu.memory.faiss_store import MIN_IVF_TRAIN, FaissMemoryStore
from dilu.testing import check_memory_store
from dilu.testing.memory_checks import MemoryContractError, sample_experiences
from dilu.types import ExperienceKind


@pytest.fixture(scope="module")
def samples():
    return sample_experiences(40, seed=11)


@pytest.mark.parametrize("make_embedder", [HashingEmbedder, SceneEmbedder])
def test_contract_in_memory(make_embedder):
    passed = check_memory_store(lambda: FaissMemoryStore(make_embedder()))
    assert "remove" in passed and "dedupe" in passed


@pytest.mark.parametrize("make_embedder", [HashingEmbedder, SceneEmbedder])
def test_contract_with_persistence(make_embedder, tmp_path):
    folders = iter(range(100))

    def reopen(store):
        target = tmp_path / f"store-{next(folders)}"
        store.save(target)
        return FaissMemoryStore.open(target)

    passed = check_memory_store(lambda: FaissMemoryStore(make_embedder()), reopen=reopen)
    assert "persist" in passed


def test_checker_catches_a_store_that_breaks_the_order():
    class Reversed(FaissMemoryStore):
        def search(self, key, k, **kw):
            return list(reversed(super().search(key, k, **kw)))

    with pytest.raises(MemoryContractError, match=r"\[search\]"):
        check_memory_store(lambda: Reversed(HashingEmbedder()))


def test_default_embedder_is_the_scene_embedder():
    store = FaissMemoryStore()
    assert store.embedder.embedder_id == "scene-features-v1"
    assert store.index_kind == "flat" and len(store) == 0


def test_search_orders_by_score_and_applies_min_score(samples):
    store = FaissMemoryStore(SceneEmbedder())
    store.add(samples)
    probe = samples[5]
    hits = store.search(probe.key, 10, scene=probe.scene)
    assert hits[0].experience.id == probe.id and hits[0].score == pytest.approx(1.0, abs=1e-5)
    assert [h.score for h in hits] == sorted((h.score for h in hits), reverse=True)
    floor = hits[4].score
    kept = store.search(probe.key, 10, scene=probe.scene, min_score=floor)
    assert [h.experience.id for h in kept] == [h.experience.id for h in hits[:5]]
    with pytest.raises(ConfigError, match="k must be >= 0"):
        store.search(probe.key, -1, scene=probe.scene)
    with pytest.raises(MemoryStoreError, match="pass scene="):
        store.search(probe.key, 3)


def test_dedupe_can_be_turned_off(samples):
    twin = samples[1].model_copy(update={"id": "twin"})
    on = FaissMemoryStore(HashingEmbedder())
    on.add([samples[1], twin])
    assert len(on) == 1 and on.ids() == [samples[1].id]
    off = FaissMemoryStore(HashingEmbedder(), dedupe=False)
    assert off.add([samples[1], twin]) == [samples[1].id, "twin"]
    assert len(off) == 2


def test_a_duplicate_within_one_batch_keeps_the_last(samples):
    store = FaissMemoryStore(HashingEmbedder())
    later = samples[2].model_copy(update={"id": "later", "reasoning": "second"})
    ids = store.add([samples[2], samples[3], later])
    assert ids == [samples[2].id, samples[3].id, samples[2].id]
    assert len(store) == 2 and store.get(samples[2].id).reasoning == "second"
    assert len(store.search(samples[2].key, 10)) == 2  # the index holds no stale vector


def test_stored_experiences_are_isolated_from_callers(samples):
    store = FaissMemoryStore(HashingEmbedder())
    mine = samples[0].model_copy(deep=True)
    store.add([mine])
    mine.reasoning = "edited after adding"
    got = store.get(samples[0].id)
    got.reasoning = "edited after getting"
    assert store.get(samples[0].id) == samples[0]
    assert next(iter(store)) == samples[0]


def test_add_validates_its_input(samples):
    store = FaissMemoryStore(HashingEmbedder(16))
    with pytest.raises(ConfigError, match="item 0 is dict"):
        store.add([{"key": "x"}])
    with pytest.raises(ConfigError, match="shape"):
        store.add(samples[:2], vectors=np.ones((3, 16), dtype=np.float32))
    with pytest.raises(ConfigError, match="unit length"):
        store.add(samples[:2], vectors=np.ones((2, 16), dtype=np.float32))
    assert len(store) == 0


def test_remove_and_stats(samples):
    store = FaissMemoryStore(SceneEmbedder())
    store.add(samples[:10])
    assert store.remove(samples[0].id) == 1  # a single id is accepted too
    assert store.remove([samples[1].id, samples[2].id, "nope"]) == 2
    stats = store.stats()
    assert stats.count == 7 and stats.index == "flat" and stats.unsaved_changes
    assert sum(stats.kinds.values()) == 7 and sum(stats.actions.values()) == 7
    assert set(stats.kinds) <= {k.value for k in ExperienceKind}
    assert samples[0].id not in store and samples[3].id in store


def test_merge_copies_vectors_from_a_store_with_the_same_embedder(samples):
    source = FaissMemoryStore(SceneEmbedder())
    source.add(samples[:12])

    class Counting(SceneEmbedder):
        calls = 0

        def embed(self, keys, scenes):
            Counting.calls += len(keys)
            return super().embed(keys, scenes)

    target = FaissMemoryStore(Counting())
    assert target.merge(source) == 12
    assert Counting.calls == 0  # vectors were copied, not recomputed
    np.testing.assert_allclose(target.vectors(source.ids()), source.vectors(source.ids()))
    other = FaissMemoryStore(HashingEmbedder())
    assert other.merge(source) == 12 and other.ids() == source.ids()
    assert other.merge(iter(samples[:3])) == 3 and len(other) == 12
    with pytest.raises(MemoryStoreError, match="no stored experience"):
        source.vectors(["missing"])


def _clustered(n, dim, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(32, dim))
    x = centres[rng.integers(0, 32, n)] + 0.4 * rng.normal(size=(n, dim))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x.astype(np.float32)


def _bulk(n):
    base = sample_experiences(1, seed=1)[0]
    return [base.model_copy(update={"id": f"e{i}", "key": f"synthetic {i}"}) for i in range(n)]


@pytest.mark.slow
def test_ivf_index_switches_on_saves_and_searches(tmp_path):
    n, dim = MIN_IVF_TRAIN + 1000, 32
    vectors = _clustered(n, dim)
    experiences = _bulk(n)
    store = FaissMemoryStore(
        HashingEmbedder(dim), index="auto", approximate_threshold=MIN_IVF_TRAIN
    )
    store.add(experiences[:1000], vectors=vectors[:1000])
    assert store.index_kind == "flat"
    store.add(experiences[1000:], vectors=vectors[1000:])
    assert store.index_kind == "ivf" and store.stats().nlist and store.nprobe
    exact = FaissMemoryStore(HashingEmbedder(dim), index="flat")
    exact.add(experiences, vectors=vectors)
    assert exact.index_kind == "flat"
    # Recall@5 of IVF against exact search, queried through stored vectors.
    agree = 0
    for i in range(0, n, 97):
        q = vectors[i : i + 1]
        a = exact._index.search(q, 5)[1][0]
        store._set_search_params()
        b = store._index.search(q, 5)[1][0]
        agree += len(set(a) & set(b))
    assert agree / (5 * len(range(0, n, 97))) >= 0.9
    assert store.remove(["e0", "e1"]) == 2 and len(store) == n - 2
    store.save(tmp_path / "ivf")
    again = FaissMemoryStore.open(tmp_path / "ivf", HashingEmbedder(dim))
    assert again.index_kind == "ivf" and len(again) == n - 2
    hit = again.search("synthetic 5", 1)
    assert hit and hit[0].experience.id in again
    assert again.get("e0") is None
    # Forcing exact search rebuilds the index from the stored vectors.
    flat = FaissMemoryStore.open(tmp_path / "ivf", HashingEmbedder(dim), index="flat")
    flat.add(_bulk(1))
    assert flat.index_kind == "flat" and len(flat) == n - 1


def test_bad_options_are_refused():
    with pytest.raises(ConfigError, match="index must be"):
        FaissMemoryStore(HashingEmbedder(), index="hnsw")
    with pytest.raises(ConfigError, match="approximate_threshold"):
        FaissMemoryStore(HashingEmbedder(), approximate_threshold=0)
    with pytest.raises(ConfigError, match="nprobe"):
        FaissMemoryStore(HashingEmbedder(), nprobe=0)
    with pytest.raises(ConfigError, match="Embedder"):
        FaissMemoryStore(embedder="scene")


def test_open_checks_the_embedder(tmp_path, samples):
    store = FaissMemoryStore(SceneEmbedder(), tmp_path / "m")
    store.add(samples[:4])
    store.save()
    with pytest.raises(MemoryMismatchError, match="built with embedder 'scene-features-v1'"):
        FaissMemoryStore.open(tmp_path / "m", HashingEmbedder(23))

    class SameIdOtherDim(HashingEmbedder):
        def __init__(self):
            super().__init__(64)
            self.embedder_id = "scene-features-v1"

    with pytest.raises(MemoryMismatchError, match="23-d vectors"):
        FaissMemoryStore.open(tmp_path / "m", SameIdOtherDim())
    reopened = FaissMemoryStore.open(tmp_path / "m")  # the manifest names a known embedder
    assert isinstance(reopened.embedder, SceneEmbedder) and len(reopened) == 4
    with pytest.raises(MemoryStoreError, match="holds no memory store"):
        FaissMemoryStore.open(tmp_path / "nothing-here")


def test_constructor_opens_an_existing_store_and_saves_back(tmp_path, samples):
    path = tmp_path / "m"
    first = FaissMemoryStore(HashingEmbedder(), path, dedupe=False)
    first.add(samples[:3])
    first.close()
    second = FaissMemoryStore(path=path)
    assert len(second) == 3 and second.dedupe is False  # options come back from the manifest
    second.add(samples[3:5])
    second.save()
    assert len(FaissMemoryStore.open(path)) == 5
    assert second.stats().generation == 2


def test_save_refuses_foreign_or_occupied_folders(tmp_path, samples):
    store = FaissMemoryStore(HashingEmbedder())
    store.add(samples[:2])
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("mine")
    with pytest.raises(MemoryStoreError, match="not empty and holds no memory store"):
        store.save(tmp_path / "notes")
    store.save(tmp_path / "a")
    other = FaissMemoryStore(HashingEmbedder())
    other.add(samples[2:3])
    with pytest.raises(MemoryStoreError, match="already holds a memory store"):
        other.save(tmp_path / "a")
    assert len(FaissMemoryStore.open(tmp_path / "a")) == 2


def test_conditional_store_save_refuses_a_newer_generation(tmp_path):
    seeds = load_seed_experiences()
    new = FaissMemoryStore(path=tmp_path / "m")  # bound to the folder, not saved yet
    new.add(seeds[4:5])
    first = FaissMemoryStore()
    first.add(seeds[:2])
    first.save(tmp_path / "m")
    with pytest.raises(MemoryChangedError, match="since this store was created"):
        new.save(if_unchanged=True)
    mine, theirs = FaissMemoryStore.open(tmp_path / "m"), FaissMemoryStore.open(tmp_path / "m")
    theirs.add(seeds[2:3])
    theirs.save()
    mine.add(seeds[3:4])
    with pytest.raises(MemoryChangedError, match="another program saved"):
        mine.save(if_unchanged=True)
    assert len(FaissMemoryStore.open(tmp_path / "m")) == 3, "their save is intact"
    assert len(mine) == 3, "my change is still in memory"
    mine.save()  # unconditional: the last save wins, as without the option
    assert {e.id for e in FaissMemoryStore.open(tmp_path / "m")} == {
        e.id for e in [*seeds[:2], seeds[3]]
    }
