from dilu.prompt import PromptBuilder
from dilu.types import Action, Experience, ExperienceKind, Provenance, ScenarioText


def _exp(i):
    return Experience(
        key=f"k{i}",
        scenario=f"scenario {i}",
        actions="1 IDLE",
        reasoning=f"reason {i}",
        action=Action.IDLE,
        kind=ExperienceKind.SEED,
        provenance=Provenance(source="seed"),
    )


def test_layout_and_order():
    b = PromptBuilder(intention="Get there fast but safely.", shot_order="similarity")
    text = ScenarioText(description="now", actions="4 SLOWER: slow", key="k")
    msgs = b.build(text, [_exp(1), _exp(2)])  # most similar first
    assert [m.role for m in msgs] == ["system", "user", "assistant", "user", "assistant", "user"]
    assert "scenario 2" in msgs[1].content and "reason 2" == msgs[2].content
    assert "scenario 1" in msgs[3].content  # the most similar sits right before the question
    assert msgs[-1].content.startswith("now") and "Get there fast" in msgs[-1].content
    assert "Final decision:" in msgs[0].content


def test_same_inputs_same_prompt_and_fixed_prefix():
    b = PromptBuilder()
    t1 = ScenarioText(description="a", actions="1 IDLE", key="a")
    t2 = ScenarioText(description="b", actions="1 IDLE", key="b")
    assert b.build(t1, [_exp(1)]) == b.build(t1, [_exp(1)])
    assert b.build(t1)[0] == b.build(t2)[0]


def test_stable_order_keeps_the_prefix_when_the_same_shots_come_back():
    from datetime import datetime, timedelta, timezone

    import pytest

    from dilu.errors import ConfigError

    start = datetime(2026, 1, 1, tzinfo=timezone.utc)
    shots = [
        _exp(i).model_copy(
            update={"provenance": Provenance(source="seed", created_at=start + timedelta(i))}
        )
        for i in range(3)
    ]
    b = PromptBuilder(shot_order="stable")
    t1 = ScenarioText(description="a", actions="1 IDLE", key="a")
    t2 = ScenarioText(description="b", actions="1 IDLE", key="b")
    first = b.build(t1, [shots[2], shots[0], shots[1]])
    second = b.build(t2, [shots[1], shots[2], shots[0]])  # same shots, another similarity order
    assert first[:-1] == second[:-1] and first[-1] != second[-1]
    assert [m.content for m in first[2:-1:2]] == ["reason 0", "reason 1", "reason 2"]
    assert PromptBuilder().shot_order == "stable"
    by_similarity = PromptBuilder(shot_order="similarity").build(t1, [shots[2], shots[0], shots[1]])
    assert by_similarity[-2].content == "reason 2"  # the most similar right before the question
    with pytest.raises(ConfigError, match="shot_order"):
        PromptBuilder(shot_order="random")  # type: ignore[arg-type]


def _dated(i):
    from datetime import datetime, timedelta, timezone

    start = datetime(2026, 1, 1, tzinfo=timezone.utc)
    return _exp(i).model_copy(
        update={
            "id": f"e{i}",
            "provenance": Provenance(source="seed", created_at=start + timedelta(i)),
        }
    )


def _reasons(msgs):
    return [m.content for m in msgs[2:-1:2]]


def test_reuse_order_keeps_the_shots_an_earlier_prompt_led_with():
    e = [_dated(i) for i in range(6)]
    b = PromptBuilder(shot_order="reuse")
    t = ScenarioText(description="a", actions="1 IDLE", key="a")
    # Nothing built yet: stable order.
    assert _reasons(b.build(t, [e[3], e[2], e[4]])) == ["reason 2", "reason 3", "reason 4"]
    # e1 is older than e2 and e3, so the stable order would put it first; "reuse" keeps
    # the run e2, e3 that the first prompt led with.
    assert _reasons(b.build(t, [e[1], e[2], e[3]])) == ["reason 2", "reason 3", "reason 1"]
    assert _reasons(PromptBuilder().build(t, [e[1], e[2], e[3]]))[0] == "reason 1"
    # A layout two prompts back counts too; the longest shared run wins.
    b.build(t, [e[0], e[5]])
    assert _reasons(b.build(t, [e[4], e[2], e[3], e[0]]))[:3] == [
        "reason 2",
        "reason 3",
        "reason 4",
    ]
    # Same shots, same layout as the last time they were seen.
    assert _reasons(b.build(t, [e[1], e[3], e[2]])) == ["reason 2", "reason 3", "reason 1"]


def test_reuse_history_is_bounded_and_checked():
    import pytest

    from dilu.errors import ConfigError

    e = [_dated(i) for i in range(4)]
    b = PromptBuilder(shot_order="reuse", reuse_history=1)
    t = ScenarioText(description="a", actions="1 IDLE", key="a")
    b.build(t, [e[2], e[3]])
    b.build(t, [e[0]])  # pushes the (e2, e3) layout out of a one-layout history
    assert _reasons(b.build(t, [e[1], e[2], e[3]])) == ["reason 1", "reason 2", "reason 3"]
    with pytest.raises(ConfigError, match="reuse_history"):
        PromptBuilder(shot_order="reuse", reuse_history=0)
    with pytest.raises(ConfigError, match="'reuse'"):
        PromptBuilder(shot_order="cache")  # type: ignore[arg-type]
