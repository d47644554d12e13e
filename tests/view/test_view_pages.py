"""The view's pages over real folders, through Starlette's test client (no browser)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

pytest.importorskip("starlette")
from starlette.testclient import TestClient  # noqa: E402

from dilu.memory.faiss_store import FaissMemoryStore  # noqa: E402
from dilu.view import ServedFolder, create_app  # noqa: E402
from dilu.view.stores import etag  # noqa: E402

BASE = "http://127.0.0.1:8765"


def client(path: Path, **kwargs) -> TestClient:
    return TestClient(create_app(ServedFolder(path, **kwargs), reviewer="tester"), base_url=BASE)


def _episode_refs(page: str) -> list[str]:
    return re.findall(r'href="/runs/([0-9a-z-]+)"', page)


def test_folder_kinds(made):
    assert [ServedFolder(made[k]).kind for k in ("drive", "eval", "learn", "memory")] == [
        "drive",
        "eval",
        "learn",
        "store",
    ]
    with pytest.raises(Exception, match="is not a folder dilu view can show"):
        ServedFolder(made["root"])


def test_eval_episode_list_filters_and_sorts(made):
    c = client(made["eval"])
    page = c.get("/runs").text
    assert page.count("<tr>") == 1 + 4  # header and 2 agents x 2 seeds
    assert "steady" in page and "careful" in page and "view-light" in page
    only = c.get("/runs", params={"agent": "careful"}).text
    assert only.count("<tr>") == 3 and "/runs/" in only
    ordered = c.get("/runs", params={"sort": "seed", "order": "desc"}).text
    seeds = re.findall(r'<td class="num">(5[12])</td>', ordered)
    assert seeds == sorted(seeds, reverse=True)
    assert "Side by side" in page and "/compare?setting=view-light&amp;seed=51" in page


def test_timeline_decision_and_frame(made):
    c = client(made["eval"])
    folder = ServedFolder(made["eval"])
    entry = next(e for e in folder.episodes() if e.agent == "careful")
    timeline = c.get(f"/runs/{entry.ref}").text
    assert timeline.count('<td class="num"><a href="/runs/') == entry.decisions
    assert "LLM" in timeline and "parsed" in timeline
    page = c.get(f"/runs/{entry.ref}/1").text
    assert "the replay matches the recorded scenes at all" in page
    assert 'id="scenario"' in page and "Final decision: 4" in page
    # The recalled experiences link to the store the agent used.
    links = re.findall(r'href="/memory/memory/([0-9a-z-]+)"', page)
    step = folder.episode(entry.ref).steps[1]
    assert links == step.decision.recalled_ids
    assert "messages</summary>" in page  # detail "full" keeps the prompt
    frame = c.get(f"/runs/{entry.ref}/frames/1.png")
    assert frame.status_code == 200 and frame.content.startswith(b"\x89PNG")
    assert c.get(f"/runs/{entry.ref}/frames/99.png").status_code == 404
    assert c.get(f"/runs/{entry.ref}/99").status_code == 404
    assert c.get("/runs/nope").status_code == 404


def test_compare_two_agents(made):
    c = client(made["eval"])
    page = c.get(
        "/compare",
        params={"setting": "view-light", "seed": "52", "a": "steady", "b": "careful", "step": "1"},
    ).text
    assert page.count('class="frame"') == 2 and "steady" in page and "careful" in page


def test_drive_run_and_a_record_the_replay_does_not_match(copy):
    c = client(copy["drive"])
    (ref,) = set(_episode_refs(c.get("/runs").text))
    assert "the replay matches" in c.get(f"/runs/{ref}/2").text
    path = copy["drive"] / "decisions.jsonl"
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    lines[2]["scene"]["ego"]["x"] += 5.0
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))
    page = client(copy["drive"]).get(f"/runs/{ref}/3").text
    assert "The replay does not match the record" in page
    assert "at decision 2, the ego&#39;s x is" in page and "Frames from decision 2 on" in page


def test_memory_search_and_scenes_like_a_decision(made):
    c = client(made["eval"])
    page = c.get("/memory").text
    assert page.count('href="/memory/memory/') == 5
    slower = sum(e.action.name == "SLOWER" for e in FaissMemoryStore.open(made["memory"]))
    assert (
        c.get("/memory", params={"action": "SLOWER"}).text.count('href="/memory/memory/') == slower
    )
    similar = c.get("/memory", params={"q": "slower vehicle ahead", "match": "similar"}).text
    assert 'class="num">0.' in similar or 'class="num">-0.' in similar
    entry = ServedFolder(made["eval"]).episodes()[0]
    like = c.get("/memory", params={"like": f"{entry.ref}/0"}).text
    assert "most like decision 0" in like and like.count('href="/memory/memory/') == 5
    store = client(made["memory"])
    assert store.get("/", follow_redirects=False).headers["location"] == "/memory"
    assert store.get("/runs").status_code == 404


def test_edit_delete_and_their_refusals_over_http(copy):
    c = client(copy["memory"])
    store = FaissMemoryStore.open(copy["memory"])
    exp = next(e for e in store if len(e.scene.available_actions) < 5)
    missing = next(
        a
        for a in ("LANE_LEFT", "LANE_RIGHT", "FASTER")
        if a not in {x.name for x in exp.scene.available_actions}
    )
    url = f"/memory/memory/{exp.id}"
    form = {
        "etag": etag(exp),
        "reasoning": "Fine.\nFinal decision: 1",
        "action": "IDLE",
        "lesson": "",
    }
    bad = c.post(url, data={**form, "action": missing, "reasoning": "Go.\nFinal decision: 0"})
    assert bad.status_code == 422 and "was not available in this scene" in bad.text
    assert "Go.\nFinal decision: 0" in bad.text, "the text typed is kept"
    empty = c.post(url, data={**form, "reasoning": "  "})
    assert empty.status_code == 422 and "the reasoning is empty" in empty.text
    assert FaissMemoryStore.open(copy["memory"]).get(exp.id) == exp, "nothing was saved"
    ok = c.post(url, data=form, follow_redirects=False)
    assert ok.status_code == 303 and ok.headers["location"] == f"{url}?saved=1"
    saved = FaissMemoryStore.open(copy["memory"]).get(exp.id)
    assert (
        saved.reasoning == "Fine.\nFinal decision: 1" and saved.provenance.reviewed_by == "tester"
    )
    stale = c.post(url, data={**form, "reasoning": "Other.\nFinal decision: 1"})
    assert stale.status_code == 409 and "changed by another edit" in stale.text
    assert "Other.\nFinal decision: 1" in stale.text
    gone = c.post(f"{url}/delete", data={"etag": etag(saved)}, follow_redirects=False)
    assert gone.status_code == 303
    assert FaissMemoryStore.open(copy["memory"]).get(exp.id) is None


def test_files_inside_only_and_local_requests_only(copy):
    (copy["eval"] / "notes.txt").write_text("hello")
    c = client(copy["eval"])
    assert c.get("/files/notes.txt").text == "hello"
    outside = c.get("/files//etc/passwd")
    assert outside.status_code == 403 and "outside the served folder" in outside.text
    assert c.get("/files/..%2F..%2Fetc%2Fpasswd").status_code == 403
    assert c.get("/files/missing.txt").status_code == 404
    app = create_app(ServedFolder(copy["memory"]))
    assert TestClient(app, base_url="http://evil.example").get("/memory").status_code == 403
    exp = next(iter(FaissMemoryStore.open(copy["memory"])))
    cross = TestClient(app, base_url=BASE).post(
        f"/memory/memory/{exp.id}/delete",
        data={"etag": etag(exp)},
        headers={"Origin": "http://evil.example"},
    )
    assert cross.status_code == 403
    assert FaissMemoryStore.open(copy["memory"]).get(exp.id) is not None


def test_learning_and_review_pages(copy):
    c = client(copy["learn"])
    learning = c.get("/learning").text
    assert "<svg" in learning and learning.count("<tr>") >= 3
    assert "success@" in learning or "correction@" in learning
    review = c.get("/review").text
    staged = list(FaissMemoryStore.open(copy["root"] / "staged"))
    assert review.count('name="verdict" value="approve"') == len(staged) > 0
    first = staged[0]
    answer = c.post(
        f"/review/{first.id}",
        data={
            "verdict": "approve",
            "etag": etag(first),
            "reasoning": "",
            "action": first.action.name,
            "lesson": "",
        },
    )
    assert answer.status_code == 422 and "the reasoning is empty" in answer.text
    c.post(f"/review/{first.id}", data={"verdict": "approve", "etag": etag(first)})
    done = c.post("/review/commit", data={}, follow_redirects=True)
    assert "Committed: 1 approved" in done.text
    assert (
        FaissMemoryStore.open(copy["root"] / "learn-memory").get(first.id).provenance.reviewed_by
        == "tester"
    )
    assert c.get("/review").text.count('name="verdict" value="approve"') == len(staged) - 1


def test_a_link_out_of_the_folder_is_refused(copy):
    (copy["eval"] / "elsewhere").symlink_to(copy["root"] / "drive" / "config.json")
    answer = client(copy["eval"]).get("/files/elsewhere")
    assert answer.status_code == 403 and "outside the served folder" in answer.text


def test_summary_records_show_their_series_and_replay_against_them(tmp_path, light):
    from dilu.eval.config import parse_config
    from dilu.eval.protocol import run_experiment

    setting, replies = light
    config = parse_config(
        {
            "name": "summary",
            "allow_scripted": True,
            "seeds": [81],
            "max_steps": 3,
            "settings": [setting.model_dump(mode="json")],
            "baselines": [],
            "detail": "summary",
            "plots": False,
            "runner": {"kind": "sequential"},
            "agents": [
                {"name": "a", "kind": "dilu", "llm": {"kind": "scripted", "replies": replies}}
            ],
        }
    )
    run_experiment(config, tmp_path / "eval")
    c = client(tmp_path / "eval")
    (entry,) = ServedFolder(tmp_path / "eval").episodes()
    timeline = c.get(f"/runs/{entry.ref}").text
    assert "keeps only the per-decision series" in timeline
    assert timeline.count('<td class="num"><a href="/runs/') == 3
    page = c.get(f"/runs/{entry.ref}/1").text
    assert "the replay matches the recorded speeds and lanes at all 3 decisions" in page
    assert "keeps no detail of the decision itself" in page
