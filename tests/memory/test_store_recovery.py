"""A store folder that lost its manifest is refused everywhere and recovered without loss."""

import pytest

from dilu.cli import main
from dilu.errors import MemoryCorruptError, MemoryStoreError
from dilu.memory import FaissMemoryStore
from dilu.memory.embedders import HashingEmbedder
from dilu.memory.exchange import export_experiences
from dilu.memory.faiss_store import MANIFEST_NAME
from dilu.testing.memory_checks import sample_experiences


def _saved(path, n=40, saves=2):
    store = FaissMemoryStore(HashingEmbedder(64), path)
    items = sample_experiences(n, seed=3)
    step = n // saves
    for i in range(saves):
        store.add(items[i * step : (i + 1) * step])
        store.save()
    return sorted(e.id for e in store)


def _orphan(tmp_path, n=40):
    path = tmp_path / "mem"
    ids = _saved(path, n)
    (path / MANIFEST_NAME).unlink()
    return path, ids


def _gens(path):
    return sorted(p.name for p in path.iterdir() if p.name.startswith("gen-"))


def run(capsys, *argv):
    code = main(["memory", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def test_the_api_refuses_a_folder_whose_manifest_is_lost(tmp_path):
    path, _ = _orphan(tmp_path)
    before = sorted(p.name for p in path.iterdir())
    with pytest.raises(MemoryCorruptError, match="dilu memory recover"):
        FaissMemoryStore(HashingEmbedder(64), path)
    with pytest.raises(MemoryCorruptError, match="generation folder"):
        FaissMemoryStore.open(path)
    # A store made elsewhere cannot be saved over the orphaned folder either.
    other = FaissMemoryStore(HashingEmbedder(64))
    other.add(sample_experiences(2, seed=9))
    with pytest.raises(MemoryCorruptError):
        other.save(path)
    assert sorted(p.name for p in path.iterdir()) == before


@pytest.mark.parametrize("command", ["init", "import", "merge", "stats"])
def test_no_memory_command_treats_the_folder_as_new(tmp_path, capsys, command):
    path, _ = _orphan(tmp_path)
    before = {p.name: p.stat().st_size for p in (path / _gens(path)[-1]).iterdir()}
    argv = {
        "init": ["init", path],
        "stats": ["stats", path],
        "import": ["import", path, tmp_path / "some.jsonl"],
        "merge": ["merge", path, tmp_path / "src"],
    }[command]
    if command == "import":
        export_experiences(sample_experiences(3, seed=8), tmp_path / "some.jsonl")
    if command == "merge":
        src = FaissMemoryStore(HashingEmbedder(64), tmp_path / "src")
        src.add(sample_experiences(3, seed=8))
        src.save()
    code, out, err = run(capsys, *argv)
    assert code == 2 and "new store" not in out
    assert "no readable MANIFEST.json" in err and "dilu memory recover" in err
    assert "memory init" not in err
    assert len(err.strip().splitlines()) == 1
    after = {p.name: p.stat().st_size for p in (path / _gens(path)[-1]).iterdir()}
    assert after == before and not (path / MANIFEST_NAME).exists()


def test_recover_rebuilds_the_manifest_and_loses_nothing(tmp_path, capsys):
    path, ids = _orphan(tmp_path)
    code, out, _ = run(capsys, "recover", path)
    assert code == 0 and f"{len(ids)} experiences" in out and "hashing" in out
    store = FaissMemoryStore.open(path)
    assert sorted(e.id for e in store) == ids
    hits = store.search(next(iter(store)).key, k=1)
    assert hits and hits[0].score == pytest.approx(1.0, abs=1e-5)
    store.add(sample_experiences(1, seed=77))
    store.save()
    assert len(FaissMemoryStore.open(path)) == len(ids) + 1
    code, _, err = run(capsys, "recover", path)
    assert code == 2 and "already holds a readable memory store" in err


def test_recover_skips_a_damaged_newer_generation_and_keeps_it(tmp_path):
    path = tmp_path / "mem"
    store = FaissMemoryStore(HashingEmbedder(64), path)
    store.add(sample_experiences(10, seed=1))
    store.save()
    first = sorted(e.id for e in store)
    store.add(sample_experiences(10, seed=2))
    store.save()
    newest = path / _gens(path)[-1]
    (newest / "experiences.jsonl").write_bytes(b"{not json}\n")
    (path / MANIFEST_NAME).write_text("{broken")
    done = FaissMemoryStore.recover(path)
    assert done.count == 10 and done.generation == 1
    assert list(done.set_aside) == [f"damaged-{newest.name}"]
    assert (path / f"damaged-{newest.name}" / "experiences.jsonl").exists()
    assert done.previous_manifest and (path / done.previous_manifest).read_text() == "{broken"
    assert sorted(e.id for e in FaissMemoryStore.open(path)) == first


def test_a_generation_from_before_store_json_needs_the_embedder_named(tmp_path, capsys):
    path, ids = _orphan(tmp_path)
    for gen in _gens(path):
        (path / gen / "store.json").unlink()
    code, _, err = run(capsys, "recover", path)
    assert code == 2 and "--embedder" in err
    embedder_id = HashingEmbedder(64).embedder_id
    code, out, _ = run(capsys, "recover", path, "--embedder", embedder_id)
    assert code == 0
    assert sorted(e.id for e in FaissMemoryStore.open(path)) == ids


def test_a_killed_first_save_is_recoverable_not_overwritten(tmp_path):
    # A first save killed after renaming its generation, before writing the manifest.
    path = tmp_path / "mem"
    ids = _saved(path, 6, saves=1)
    (path / MANIFEST_NAME).unlink()
    with pytest.raises(MemoryCorruptError):
        FaissMemoryStore(HashingEmbedder(64), path).save()
    assert FaissMemoryStore.recover(path).count == 6
    assert sorted(e.id for e in FaissMemoryStore.open(path)) == ids


def test_a_regular_file_and_a_foreign_folder_get_plain_errors(tmp_path, capsys):
    afile = tmp_path / "notes.txt"
    afile.write_text("hello")
    code, _, err = run(capsys, "stats", afile)
    assert code == 2 and "is a file" in err and "init" not in err
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "cat.jpg").write_bytes(b"\xff\xd8")
    export_experiences(sample_experiences(2, seed=1), tmp_path / "x.jsonl")
    code, _, err = run(capsys, "import", foreign, tmp_path / "x.jsonl")
    assert code == 2 and "not empty and holds no memory store" in err
    assert sorted(p.name for p in foreign.iterdir()) == ["cat.jpg"]
    with pytest.raises(MemoryStoreError, match="is not a folder"):
        FaissMemoryStore.recover(afile)
