import pytest

from dilu.errors import MemoryMismatchError
from dilu.memory.embedders import HashingEmbedder, SceneEmbedder
from dilu.testing import check_memory_store
from dilu.testing.memory_checks import sample_experiences

pytest.importorskip("chromadb")

from dilu.memory.chroma_store import ChromaMemoryStore  # noqa: E402


@pytest.mark.slow
@pytest.mark.parametrize("make_embedder", [HashingEmbedder, SceneEmbedder])
def test_chroma_store_passes_the_contract(make_embedder, tmp_path):
    folders = iter(range(100))

    def reopen(store):
        # Copy into a persistent collection, then open it again from disk.
        target = tmp_path / f"chroma-{next(folders)}"
        disk = ChromaMemoryStore(store.embedder, target)
        disk.add(list(store))
        return ChromaMemoryStore(path=target)

    passed = check_memory_store(lambda: ChromaMemoryStore(make_embedder()), reopen=reopen)
    assert {"remove", "dedupe", "persist"} <= set(passed)


@pytest.mark.slow
def test_chroma_store_refuses_another_embedder_and_keeps_order(tmp_path):
    samples = sample_experiences(6, seed=21)
    store = ChromaMemoryStore(SceneEmbedder(), tmp_path / "c")
    store.add(samples[:4])
    store.add([samples[1].model_copy(update={"reasoning": "changed"}), *samples[4:]])
    assert [e.id for e in store] == [e.id for e in samples]
    assert store.get(samples[1].id).reasoning == "changed"
    with pytest.raises(MemoryMismatchError, match="scene-features-v1"):
        ChromaMemoryStore(HashingEmbedder(), tmp_path / "c")
    again = ChromaMemoryStore(path=tmp_path / "c")
    assert isinstance(again.embedder, SceneEmbedder) and len(again) == 6
    hits = again.search(samples[2].key, 2, scene=samples[2].scene)
    assert hits[0].experience.id == samples[2].id and hits[0].score == pytest.approx(1, abs=1e-4)
