"""The distilled models dilu ships: SmolLM2-135M with the driving adapters of docs/distill.md."""

from __future__ import annotations

import json

import pytest

from dilu._io import sha256_file
from dilu.agent import DriverAgent
from dilu.envs.highway import HighwayEnvironment
from dilu.llm.models import DISTILLED_MODELS, PACKAGED_MODELS, resolve_model_files
from dilu.prompt import PromptStyle
from dilu.types import DecodeStatus

NAMES = [
    "smollm2-135m-driver",
    "smollm2-135m-driver-r2",
    "smollm2-135m-driver-r4",
    "smollm2-135m-driver-r9",
]


@pytest.mark.parametrize("NAME", NAMES)
def test_the_shipped_adapter_matches_its_record(NAME: str) -> None:
    assert NAME in DISTILLED_MODELS, "the package ships the adapter (package-data llm/adapters)"
    model = DISTILLED_MODELS[NAME]
    assert model.base in PACKAGED_MODELS
    base, adapter = resolve_model_files(NAME)
    record = model.record()
    assert adapter is not None and adapter.name == record["file"]
    assert sha256_file(adapter) == record["sha256"], "the adapter is the one measured"
    assert base.name == record["base_model"]
    assert record["recipe"]["config"]["base_model"] == model.base
    # A merged dataset (rounds 4 and 9) names its sources' recipes, merges among them; each
    # build asked brief questions.
    builds, recipes = 0, [record["dataset"]["recipe"]]
    while recipes:
        recipe = recipes.pop()
        if "sources" in recipe:
            recipes += [source["recipe"] for source in recipe["sources"]]
        else:
            assert recipe["description"] == "brief"
            builds += 1
    assert builds >= 1


# Round 9 was trained on from round 6, which dilu does not ship (docs/distill.md, "Round 6").
@pytest.mark.parametrize(("EARLIER", "LATER"), [(NAMES[0], NAMES[1]), (NAMES[1], NAMES[2])])
def test_each_round_was_trained_on_from_the_adapter_dilu_ships_before_it(
    EARLIER: str, LATER: str
) -> None:
    earlier, later = DISTILLED_MODELS[EARLIER], DISTILLED_MODELS[LATER]
    recipe = later.record()["recipe"]
    assert recipe["config"]["init_adapter"] == earlier.name
    assert recipe["init_adapter_sha256"] == sha256_file(earlier.adapter_path)


@pytest.mark.llama
@pytest.mark.slow
@pytest.mark.parametrize("NAME", NAMES)
def test_the_distilled_model_answers_a_brief_question_with_a_decision(NAME: str) -> None:
    from dilu.llm.llama_cpp import LlamaCppClient

    llm = LlamaCppClient(NAME, n_threads=1, max_tokens=48)
    try:
        assert llm.lora_path is not None and llm.lora_path.name == f"{NAME}.gguf"
        _decides_on_a_brief_question(llm)
    finally:
        llm.close()


def _decides_on_a_brief_question(llm) -> None:
    agent = DriverAgent(llm, None, few_shot=0, prompt=PromptStyle(description="brief"))
    with HighwayEnvironment("lane-4-density-2") as env:
        scene = env.reset(3102)
        decision = agent.decide(scene)
    assert decision.status is DecodeStatus.PARSED, decision.raw_text
    assert decision.action in scene.available_actions
    assert decision.raw_text.rstrip().splitlines()[-1].startswith("Final decision:")


@pytest.mark.llama
@pytest.mark.slow
def test_the_merged_variant_is_derived_once_into_the_cache_and_drives(tmp_path) -> None:
    from dilu.llm.llama_cpp import LlamaCppClient

    model = DISTILLED_MODELS["smollm2-135m-driver-r9-q8"]
    assert model.merged == "q8_0" and model.adapter == DISTILLED_MODELS[NAMES[-1]].adapter
    path, adapter = model.files(cache_dir=tmp_path)
    assert adapter is None and path == tmp_path / "smollm2-135m-driver-r9-q8.gguf"
    record = json.loads(path.with_suffix(".json").read_text())
    assert record["adapter_sha256"] == model.record()["sha256"]
    assert record["sha256"] == sha256_file(path)
    made = path.stat().st_mtime_ns
    assert model.files(cache_dir=tmp_path)[0].stat().st_mtime_ns == made, "derived once"
    # A record of another adapter (an upgraded dilu) makes it derive the file again.
    path.with_suffix(".json").write_text(json.dumps({**record, "adapter_sha256": "0" * 64}))
    model.files(cache_dir=tmp_path)
    assert json.loads(path.with_suffix(".json").read_text()) == record

    llm = LlamaCppClient(str(path), n_threads=1, max_tokens=48)
    try:
        assert llm.lora_path is None
        _decides_on_a_brief_question(llm)
    finally:
        llm.close()
