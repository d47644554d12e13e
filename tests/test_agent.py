from collections.abc import Iterator

import pytest

from dilu import (
    Action,
    DecisionPath,
    DecodeStatus,
    Descriptor,
    DriverAgent,
    EpisodeOutcome,
    Experience,
    ExperienceKind,
    MemoryStore,
    Provenance,
    Recall,
    ScenarioText,
)
from dilu.errors import ConfigError, LLMRateLimitError, LLMTimeoutError
from dilu.testing import ScriptedLLM, TinyEnvironment


class PlainDescriptor(Descriptor):
    def describe(self, scene):
        lead = min(
            (
                o.x - scene.ego.x
                for o in scene.others
                if o.lane == scene.ego.lane and o.x > scene.ego.x
            ),
            default=None,
        )
        return ScenarioText(
            description=f"lane {scene.ego.lane}, speed {scene.ego.speed:.0f}, lead {lead}",
            actions="\n".join(f"{a.value} {a.name}" for a in scene.available_actions),
            key=f"lane {scene.ego.lane}",
        )


class ListMemory(MemoryStore):
    """A user-written store: recalls by exact key match, to show the agent needs no FAISS."""

    def __init__(self):
        self.items: list[Experience] = []

    def add(self, experiences):
        new = list(experiences)
        self.items.extend(new)
        return [e.id for e in new]

    def search(self, key, k, *, scene=None, min_score=None):
        hits = [Recall(experience=e, score=1.0 if e.key == key else 0.0) for e in self.items]
        hits.sort(key=lambda r: -r.score)
        return [h for h in hits if min_score is None or h.score >= min_score][:k]

    def __iter__(self) -> Iterator[Experience]:
        return iter(self.items)


def _agent(llm, memory=None, **kw):
    return DriverAgent(llm, memory, descriptor=PlainDescriptor(), **kw)


def test_decide_records_everything():
    llm = ScriptedLLM.always(4, "Car ahead is slow.")
    env = TinyEnvironment()
    scene = env.reset(1)
    d = _agent(llm).decide(scene)
    assert d.action is Action.SLOWER and d.status is DecodeStatus.PARSED
    assert d.path is DecisionPath.LLM and d.llm_calls == 1
    assert d.prompt[0].role == "system" and "lane 1" in d.prompt[-1].content
    assert d.raw_text.endswith("Final decision: 4")
    assert d.scenario is not None and d.prompt_tokens > 0
    assert {"describe", "recall", "prompt", "llm", "decode"} <= set(d.timings)


def test_reask_uses_choices_and_counts_tokens():
    llm = ScriptedLLM(["I am not sure.", "1"], cycle=True)
    d = _agent(llm).decide(TinyEnvironment().reset(0))
    assert d.status is DecodeStatus.REASKED and d.action is Action.IDLE and d.llm_calls == 2
    _, settings = llm.requests[1]
    assert settings is not None and settings.choices == [
        str(a.value) for a in TinyEnvironment().reset(0).available_actions
    ]
    assert llm.requests[1][0][-2].role == "assistant"


def test_llm_failure_falls_back_and_is_recorded():
    llm = ScriptedLLM([LLMTimeoutError("no answer from http://x in 1 s")], cycle=True)
    d = _agent(llm).decide(TinyEnvironment().reset(0))
    assert d.status is DecodeStatus.FALLBACK and d.action is Action.SLOWER
    assert "LLMTimeoutError" in (d.error or "")


def test_failed_reask_falls_back():
    llm = ScriptedLLM(["hmm", LLMRateLimitError("429 from http://x")], cycle=True)
    d = _agent(llm).decide(TinyEnvironment().reset(0))
    assert d.status is DecodeStatus.FALLBACK and "429" in (d.error or "")


def test_recall_places_experiences_in_prompt():
    mem = ListMemory()
    exp = Experience(
        key="lane 1",
        scenario="an earlier scene",
        actions="1 IDLE",
        reasoning="Keep going.\nFinal decision: 1",
        action=Action.IDLE,
        kind=ExperienceKind.SEED,
        provenance=Provenance(source="seed"),
    )
    mem.add([exp])
    llm = ScriptedLLM.always(1)
    d = _agent(llm, mem, few_shot=2).decide(TinyEnvironment().reset(0))
    assert d.recalled_ids == [exp.id] and d.recalled_scores == [1.0]
    roles = [m.role for m in d.prompt]
    assert roles == ["system", "user", "assistant", "user"]
    assert "an earlier scene" in d.prompt[1].content


def test_zero_shot_when_few_shot_is_zero():
    mem = ListMemory()
    mem.add(
        [
            Experience(
                key="lane 1",
                scenario="x",
                reasoning="y",
                action=Action.IDLE,
                kind=ExperienceKind.SEED,
                provenance=Provenance(source="seed"),
            )
        ]
    )
    d = _agent(ScriptedLLM.always(1), mem, few_shot=0).decide(TinyEnvironment().reset(0))
    assert d.recalled_ids == [] and len(d.prompt) == 2


def test_whole_episode_with_scripted_client():
    env = TinyEnvironment(decisions=6)
    result = _agent(ScriptedLLM.always(4)).run_episode(env, seed=3)
    assert result.outcome in (EpisodeOutcome.COMPLETED, EpisodeOutcome.COLLISION)
    assert result.success_steps == len(result.steps) - (1 if result.crashed else 0)
    assert all(s.decision.action in s.scene.available_actions for s in result.steps)
    again = _agent(ScriptedLLM.always(4)).run_episode(env, seed=3)
    assert again.actions() == result.actions() and again.success_steps == result.success_steps


def test_crash_is_a_collision_not_a_success():
    env = TinyEnvironment(lanes=1, cars=1, decisions=30, speed_levels=(10.0, 30.0))
    result = _agent(ScriptedLLM.always(3)).run_episode(env, seed=0)
    assert result.crashed and result.outcome is EpisodeOutcome.COLLISION
    assert result.success_steps == len(result.steps) - 1 and not result.succeeded


def test_errors_are_recorded_as_errors():
    class Broken(PlainDescriptor):
        def describe(self, scene):
            raise RuntimeError("descriptor bug")

    agent = DriverAgent(ScriptedLLM.always(1), descriptor=Broken())
    result = agent.run_episode(TinyEnvironment(), seed=0)
    assert result.outcome is EpisodeOutcome.ERROR and "descriptor bug" in (result.error or "")
    assert not result.succeeded


def test_max_steps_stops_early():
    result = _agent(ScriptedLLM.always(1)).run_episode(TinyEnvironment(cars=0), 0, max_steps=3)
    assert len(result.steps) == 3 and result.outcome is EpisodeOutcome.STOPPED


def test_bad_arguments():
    with pytest.raises(ConfigError):
        _agent(ScriptedLLM.always(1), few_shot=-1)
    with pytest.raises(ConfigError, match="LLMClient"):
        DriverAgent(object(), descriptor=PlainDescriptor())  # type: ignore[arg-type]


def test_two_agents_side_by_side():
    a = _agent(ScriptedLLM.always(4))
    b = _agent(ScriptedLLM.always(1))
    scene = TinyEnvironment().reset(0)
    assert a.decide(scene).action is Action.SLOWER and b.decide(scene).action is Action.IDLE


def test_redescribe_examples_words_stored_scenes_like_the_question():
    env = TinyEnvironment()
    stored_scene = env.reset(3)
    mem = ListMemory()
    with_scene = Experience(
        key="lane 1",
        scenario="written long ago in another style",
        actions="1 IDLE: keep going",
        reasoning="Keep going.\nFinal decision: 1",
        action=Action.IDLE,
        kind=ExperienceKind.SUCCESS,
        scene=stored_scene,
        provenance=Provenance(source="learn"),
    )
    without_scene = with_scene.model_copy(
        update={"id": "no-scene", "scene": None, "scenario": "kept as stored"}
    )
    mem.add([with_scene, without_scene])
    scene = env.reset(0)
    plain = _agent(ScriptedLLM.always(1), mem, few_shot=2).decide(scene)
    redone = _agent(ScriptedLLM.always(1), mem, few_shot=2, redescribe_examples=True).decide(scene)
    assert "written long ago" in "".join(m.content for m in plain.prompt)
    shown = "".join(m.content for m in redone.prompt)
    assert "written long ago" not in shown and "kept as stored" in shown
    assert PlainDescriptor().describe(stored_scene).description in shown
    assert "Keep going.\nFinal decision: 1" in shown  # reasoning shown unchanged
    assert next(iter(mem)).scenario == "written long ago in another style"  # store untouched


def test_compact_prompt_style_on_the_real_descriptor():
    from pydantic import ValidationError

    from dilu.describe.highway import HighwayDescriptor
    from dilu.prompt import COMPACT_SYSTEM_PROMPT, PromptStyle

    style = PromptStyle(description="compact", intention="Get home.")
    agent = DriverAgent(ScriptedLLM.always(1), prompt=style)
    assert isinstance(agent.descriptor, HighwayDescriptor) and agent.descriptor.style == "compact"
    assert agent.redescribe_examples and agent.intention == "Get home."
    d = agent.decide(TinyEnvironment().reset(0))
    assert d.prompt[0].content == COMPACT_SYSTEM_PROMPT
    assert d.prompt[-1].content.startswith("Road: ")
    assert DriverAgent(ScriptedLLM.always(1), prompt=PromptStyle()).redescribe_examples is False
    with pytest.raises(ValidationError, match="'full', 'compact' or 'brief'"):
        PromptStyle(description="tiny")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="not both"):
        DriverAgent(ScriptedLLM.always(1), prompt=style, descriptor=HighwayDescriptor())


class ScriptedRecalls(MemoryStore):
    """Answers each search with the next of a list of (id, score) rankings."""

    def __init__(self, rankings):
        self.rankings = list(rankings)
        self.asked: list[int] = []
        self.exps = {
            i: Experience(
                id=i,
                key=i,
                scenario=f"scene {i}",
                reasoning=f"Example {i}.\nFinal decision: 1",
                action=Action.IDLE,
                kind=ExperienceKind.SEED,
                provenance=Provenance(source="seed"),
            )
            for ranking in self.rankings
            for i, _ in ranking
        }

    def add(self, experiences):
        raise NotImplementedError("read-only test store")

    def search(self, key, k, *, scene=None, min_score=None):
        self.asked.append(k)
        ranking = self.rankings.pop(0)
        return [Recall(experience=self.exps[i], score=s) for i, s in ranking][:k]

    def __iter__(self):
        return iter(self.exps.values())

    def __len__(self):
        return len(self.exps)


def test_sticky_margin_keeps_earlier_examples_that_are_nearly_as_similar():
    first = [("a", 0.9), ("b", 0.8), ("c", 0.79), ("d", 0.5)]
    second = [("c", 0.9), ("d", 0.85), ("a", 0.83), ("b", 0.6)]
    scene = TinyEnvironment().reset(0)

    plain = _agent(ScriptedLLM.always(1), ScriptedRecalls([first, second]), few_shot=2)
    assert [plain.decide(scene).recalled_ids for _ in range(2)] == [["a", "b"], ["c", "d"]]

    mem = ScriptedRecalls([first, second, second])
    sticky = _agent(ScriptedLLM.always(1), mem, few_shot=2, sticky_margin=0.05)
    assert sticky.decide(scene).recalled_ids == ["a", "b"]
    # "a" scores 0.83, within 0.05 of the 2nd best (0.85): kept; "b" (0.6) is not.
    second_decision = sticky.decide(scene)
    assert second_decision.recalled_ids == ["c", "a"]
    assert second_decision.recalled_scores == [0.9, 0.83]
    assert "scene a" in second_decision.prompt[1].content + second_decision.prompt[3].content
    assert mem.asked == [4, 4]  # twice few_shot candidates
    # A new episode starts with the nearest ones again.
    sticky.reset()
    assert sticky.decide(scene).recalled_ids == ["c", "d"]


def test_sticky_margin_must_be_a_similarity_margin():
    with pytest.raises(ConfigError, match="sticky_margin"):
        _agent(ScriptedLLM.always(1), sticky_margin=-0.1)
    with pytest.raises(ConfigError, match="between 0 and 2"):
        _agent(ScriptedLLM.always(1), sticky_margin=3)
