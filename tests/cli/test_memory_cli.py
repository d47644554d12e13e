import json

import pytest

from dilu.cli import main
from dilu.memory import FaissMemoryStore, load_seed_experiences
from dilu.memory.exchange import import_experiences, read_header
from dilu.testing.memory_checks import sample_experiences
from dilu.types import Action, ExperienceKind


def run(capsys, *argv):
    code = main(["memory", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def test_init_stats_and_refusing_to_overwrite(tmp_path, capsys):
    store = tmp_path / "mem"
    code, out, _ = run(capsys, "init", store)
    assert code == 0 and "5 experiences" in out and "scene-features-v1" in out
    code, out, _ = run(capsys, "stats", store, "--json")
    stats = json.loads(out)
    assert code == 0 and stats["count"] == 5 and stats["kinds"] == {"seed": 5}
    code, out, _ = run(capsys, "stats", store)
    assert "experiences  5" in out and "flat" in out
    code, _, err = run(capsys, "init", store)
    assert code == 2 and "already holds a memory store" in err


def test_search_by_stored_experience_and_by_scene_file(tmp_path, capsys):
    store = tmp_path / "mem"
    run(capsys, "init", store)
    seed = load_seed_experiences()[2]
    code, out, _ = run(capsys, "search", store, "--like", seed.id, "-k", "2", "--json")
    hits = json.loads(out)
    assert code == 0 and len(hits) == 2 and hits[0]["id"] == seed.id
    assert hits[0]["score"] >= hits[1]["score"]
    scene_file = tmp_path / "scene.json"
    scene_file.write_text(seed.scene.model_dump_json())
    code, out, _ = run(capsys, "search", store, "--scene-file", scene_file, "-k", "1")
    assert code == 0 and out.startswith("1. score 1.000") and "Final decision" in out
    code, _, err = run(capsys, "search", store)
    assert code == 2 and "exactly one query" in err
    code, _, err = run(capsys, "search", store, "a text key")
    assert code == 2 and "recalls by scene" in err and "--like" in err


def test_text_query_on_a_hashing_store(tmp_path, capsys):
    store = tmp_path / "mem"
    run(capsys, "init", store, "--embedder", "hashing")
    seed = load_seed_experiences()[0]
    code, out, _ = run(capsys, "search", store, seed.key, "-k", "1", "--full")
    assert code == 0 and seed.id in out and seed.reasoning.splitlines()[0] in out


def test_export_import_round_trip_re_embeds(tmp_path, capsys):
    source = tmp_path / "a"
    run(capsys, "init", source)
    extra = FaissMemoryStore.open(source)
    extra.add(sample_experiences(6, seed=3))
    extra.save()
    out_file = tmp_path / "all.jsonl"
    code, out, _ = run(capsys, "export", source, out_file)
    assert code == 0 and "exported 11" in out
    header = read_header(out_file)
    assert header.count == 11 and header.source["embedder_id"] == "scene-features-v1"
    assert import_experiences(out_file) == list(FaissMemoryStore.open(source))

    code, out, _ = run(capsys, "export", source, tmp_path / "seeds.jsonl", "--kind", "seed")
    assert "exported 5" in out
    target = tmp_path / "b"
    code, out, _ = run(capsys, "import", target, out_file, "--embedder", "hashing")
    assert code == 0 and "0 -> 11" in out and "new store" in out
    imported = FaissMemoryStore.open(target)
    assert imported.embedder.embedder_id.startswith("hashing") and list(imported) == list(extra)
    code, out, _ = run(capsys, "import", target, out_file)
    assert "11 -> 11" in out  # repeated keys update instead of duplicating


def test_merge_stores(tmp_path, capsys):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    run(capsys, "init", a)
    run(capsys, "init", b, "--empty")
    store = FaissMemoryStore.open(b)
    store.add(sample_experiences(4, seed=8))
    store.save()
    code, out, err = run(capsys, "merge", c, a, b)
    assert code == 0 and "0 -> 9" in out and "read 5 experiences" in err
    merged = FaissMemoryStore.open(c)
    expected = FaissMemoryStore.open(a).ids() + FaissMemoryStore.open(b).ids()
    assert merged.ids() == expected
    code, _, err = run(capsys, "merge", a, a)
    assert code == 2 and "into itself" in err


def test_bad_input_gets_clear_errors(tmp_path, capsys):
    code, _, err = run(capsys, "stats", tmp_path / "missing")
    assert code == 2 and "dilu memory init" in err
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"format": "something"}\n')
    code, _, err = run(capsys, "import", tmp_path / "m", bad)
    assert code == 2 and "dilu-experiences" in err
    code, _, err = run(capsys, "init", tmp_path / "m", "--embedder", "nope")
    assert code == 2 and "unknown embedder" in err


def test_seed_experiences_are_varied_and_compact():
    seeds = load_seed_experiences()
    assert len(seeds) == 5 and len({e.id for e in seeds}) == 5
    assert all(e.kind is ExperienceKind.SEED and e.scene is not None for e in seeds)
    actions = {e.action for e in seeds}
    assert Action.IDLE in actions and Action.SLOWER in actions
    assert actions & {Action.LANE_LEFT, Action.LANE_RIGHT}
    for e in seeds:
        # short enough that a model copying it reaches its decision line within the
        # embedded client's 160-token answer budget (about 125 tokens at 70 words)
        words = len(e.reasoning.split())
        assert 50 <= words <= 80, (e.id, words)
        assert e.reasoning.strip().splitlines()[-1] == f"Final decision: {e.action.value}"
        assert e.action in e.scene.available_actions
        assert e.provenance.setting == "lane-4-density-2"
        assert e.provenance.seed is not None and e.provenance.seed not in _protocol_seeds()


def _protocol_seeds():
    from dilu.config import PROTOCOL_SEEDS

    return set(PROTOCOL_SEEDS)


def test_seed_file_matches_the_descriptor():
    from dilu.describe import HighwayDescriptor

    for e in load_seed_experiences():
        text = HighwayDescriptor().describe(e.scene)
        assert (e.key, e.scenario, e.actions) == (text.key, text.description, text.actions)


@pytest.mark.parametrize("argv", [["memory"], ["memory", "stats"]])
def test_usage_errors_exit_nonzero(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
