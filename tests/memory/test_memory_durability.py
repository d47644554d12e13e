"""A store must survive a process killed at any point of a save, a full disk, and damaged files."""

import errno
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dilu.errors import MemoryCorruptError, MemoryStoreError
from dilu.memory import faiss_layout
from dilu.memory.embedders import HashingEmbedder
from dilu.memory.faiss_store import MANIFEST_NAME, SAVE_STAGES, FaissMemoryStore
from dilu.testing.memory_checks import sample_experiences

SRC = str(Path(faiss_layout.__file__).resolve().parents[2])

# The child opens the saved state A, changes it into state B, and saves, pausing forever
# at the named stage (or looping saves of A and B when the stage is "loop").
CHILD = r"""
import sys, time
from dilu.memory import faiss_layout
from dilu.memory.embedders import HashingEmbedder
from dilu.memory.faiss_store import FaissMemoryStore
from dilu.testing.memory_checks import sample_experiences

path, stage = sys.argv[1], sys.argv[2]
store = FaissMemoryStore.open(path, HashingEmbedder(64))
first = store.ids()[0]
extra = sample_experiences(60, seed=5)
store.add(extra)
store.remove([first])

def pause(s):
    if s == stage:
        print("AT", s, flush=True)
        time.sleep(120)

if stage == "loop":
    print("READY", flush=True)
    while True:
        store.remove([e.id for e in extra])
        store.save()
        store.add(extra)
        store.save()
faiss_layout._checkpoint = pause
store.save()
print("DONE", flush=True)
time.sleep(120)
"""


def _state_a(path):
    store = FaissMemoryStore(HashingEmbedder(64), path)
    store.add(sample_experiences(25, seed=4))
    store.save()
    return [e.model_dump() for e in store]


def _state_b(a):
    extra = sample_experiences(60, seed=5)
    return a[1:] + [e.model_dump() for e in extra]


def _child(path, stage):
    env = {**os.environ, "PYTHONPATH": SRC, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path), stage],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def _wait_for(proc, word, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if line.startswith(word):
            return line.strip()
        if not line and proc.poll() is not None:
            raise AssertionError(f"child exited early: {proc.stderr.read()}")
    raise AssertionError(f"child never printed {word}")


def _contents(path):
    return [e.model_dump() for e in FaissMemoryStore.open(path, HashingEmbedder(64))]


@pytest.mark.slow
@pytest.mark.parametrize("stage", SAVE_STAGES)
def test_kill_at_any_stage_of_a_save_leaves_a_loadable_store(tmp_path, stage):
    path = tmp_path / "m"
    a = _state_a(path)
    proc = _child(path, stage)
    try:
        _wait_for(proc, "AT")
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
        proc.stdout.close()
        proc.stderr.close()
    after = _contents(path)
    switched = SAVE_STAGES.index(stage) >= SAVE_STAGES.index("manifest-switched")
    assert after == (_state_b(a) if switched else a)
    # The next save clears whatever the killed one left behind.
    store = FaissMemoryStore.open(path, HashingEmbedder(64))
    store.add(sample_experiences(1, seed=99))
    store.save()
    leftovers = [p.name for p in path.iterdir() if p.name.startswith(".tmp") or ".tmp-" in p.name]
    assert leftovers == []
    assert len([p for p in path.iterdir() if p.name.startswith("gen-")]) <= 2


@pytest.mark.slow
def test_kill_at_random_times_during_repeated_saves(tmp_path):
    path = tmp_path / "m"
    a = _state_a(path)
    b = _state_b(a)
    smaller = a[1:]  # the loop alternates between B-without-extra and B
    rng = random.Random(0)
    for _ in range(5):
        proc = _child(path, "loop")
        try:
            _wait_for(proc, "READY")
            time.sleep(rng.uniform(0.0, 0.4))
            os.kill(proc.pid, signal.SIGKILL)
        finally:
            proc.wait(timeout=30)
            proc.stdout.close()
            proc.stderr.close()
        after = _contents(path)
        assert after in (a, b, smaller)
        # Start the next round from state A again.
        shutil.rmtree(path)
        assert _state_a(path) == a


@pytest.mark.parametrize("stage", SAVE_STAGES[: SAVE_STAGES.index("manifest-switched")])
def test_a_full_disk_during_save_keeps_the_previous_state(tmp_path, monkeypatch, stage):
    path = tmp_path / "m"
    a = _state_a(path)
    store = FaissMemoryStore.open(path, HashingEmbedder(64))
    store.add(sample_experiences(5, seed=8))

    def full(s):
        if s == stage:
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(faiss_layout, "_checkpoint", full)
    with pytest.raises(MemoryStoreError, match="No space left on device.*previously saved state"):
        store.save()
    monkeypatch.undo()
    assert _contents(path) == a
    assert [p.name for p in path.iterdir() if "tmp" in p.name] == []
    assert len(store) == len(a) + 5 and store.stats().unsaved_changes  # nothing lost in memory
    store.save()
    assert len(_contents(path)) == len(a) + 5


def _saved(tmp_path, n=10):
    path = tmp_path / "m"
    store = FaissMemoryStore(HashingEmbedder(64), path)
    store.add(sample_experiences(n, seed=2))
    store.save()
    manifest = json.loads((path / MANIFEST_NAME).read_text())
    return path, path / manifest["data_dir"]


@pytest.mark.parametrize("name", ["index.faiss", "experiences.jsonl", "catalog.json"])
def test_a_flipped_byte_is_caught_by_the_checksum(tmp_path, name):
    path, data = _saved(tmp_path)
    target = data / name
    raw = bytearray(target.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    target.write_bytes(bytes(raw))
    with pytest.raises(MemoryCorruptError, match=f"{name} fails its sha256"):
        FaissMemoryStore.open(path, HashingEmbedder(64))


def test_truncated_or_missing_files_are_reported(tmp_path):
    path, data = _saved(tmp_path)
    lines = (data / "experiences.jsonl").read_bytes()
    (data / "experiences.jsonl").write_bytes(lines[: len(lines) // 2])
    with pytest.raises(MemoryCorruptError, match="has .* bytes, the manifest says"):
        FaissMemoryStore.open(path, HashingEmbedder(64), verify=False)
    (data / "experiences.jsonl").write_bytes(lines)
    assert len(FaissMemoryStore.open(path, HashingEmbedder(64))) == 10
    (data / "catalog.json").unlink()
    with pytest.raises(MemoryCorruptError, match="catalog.json is missing"):
        FaissMemoryStore.open(path, HashingEmbedder(64))


def test_a_damaged_manifest_is_reported(tmp_path):
    path, _ = _saved(tmp_path)
    manifest = path / MANIFEST_NAME
    text = manifest.read_text()
    manifest.write_text(text[: len(text) // 2])
    with pytest.raises(MemoryCorruptError, match="not valid JSON"):
        FaissMemoryStore.open(path, HashingEmbedder(64))
    data = json.loads(text)
    manifest.write_text(json.dumps({**data, "format": "something-else"}))
    with pytest.raises(MemoryCorruptError, match="not a dilu-faiss-memory manifest"):
        FaissMemoryStore.open(path, HashingEmbedder(64))
    manifest.write_text(json.dumps({**data, "format_version": 99}))
    with pytest.raises(MemoryStoreError, match="upgrade dilu"):
        FaissMemoryStore.open(path, HashingEmbedder(64))
    del data["count"]
    manifest.write_text(json.dumps(data))
    with pytest.raises(MemoryCorruptError, match="count"):
        FaissMemoryStore.open(path, HashingEmbedder(64))


def test_consistent_but_wrong_contents_are_reported(tmp_path):
    path, data = _saved(tmp_path)
    manifest = json.loads((path / MANIFEST_NAME).read_text())
    manifest["count"] = 11
    (path / MANIFEST_NAME).write_text(json.dumps(manifest))
    with pytest.raises(MemoryCorruptError, match="every column"):
        FaissMemoryStore.open(path, HashingEmbedder(64))


def test_no_file_is_a_pickle_and_old_generations_are_collected(tmp_path):
    path, _ = _saved(tmp_path)
    store = FaissMemoryStore.open(path, HashingEmbedder(64))
    for i in range(3):
        store.add(sample_experiences(1, seed=50 + i))
        store.save()
    gens = sorted(p.name for p in path.iterdir() if p.name.startswith("gen-"))
    assert gens == ["gen-000003", "gen-000004"]  # the current one and the one before
    for file in path.rglob("*"):
        if file.is_file() and file.stat().st_size:
            assert not file.read_bytes().startswith(b"\x80"), f"{file} looks like a pickle"
    manifest = json.loads((path / MANIFEST_NAME).read_text())
    assert manifest["format_version"] == 1 and manifest["embedder_id"] == "hashing-bow-v1:64"
    assert set(manifest["files"]) == {"index.faiss", "experiences.jsonl", "catalog.json"}


def test_a_reader_of_the_previous_generation_still_finds_its_files(tmp_path):
    path, old_data = _saved(tmp_path)
    writer = FaissMemoryStore.open(path, HashingEmbedder(64))
    writer.add(sample_experiences(2, seed=77))
    writer.save()
    assert old_data.is_dir() and len(list(old_data.iterdir())) == 4  # 3 data files + store.json
