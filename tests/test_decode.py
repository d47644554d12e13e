from hypothesis import given, settings
from hypothesis import strategies as st

from dilu.decode import FinalLineDecoder
from dilu.types import Action, DecodeStatus

ALL = list(Action)


def test_parses_id_and_name_forms():
    d = FinalLineDecoder()
    assert d.parse("reasoning\nFinal decision: 4", ALL) is Action.SLOWER
    assert d.parse("Final decision: SLOWER", ALL) is Action.SLOWER
    assert d.parse("final answer - 0 (LANE_LEFT)", ALL) is Action.LANE_LEFT
    assert d.parse("**Final decision:** `2`", ALL) is Action.LANE_RIGHT
    assert d.parse("3", ALL) is Action.FASTER
    assert d.parse(" idle. ", ALL) is Action.IDLE


def test_uses_the_last_decision_line():
    text = "Final decision: 3 would be risky.\nSo instead:\nFinal decision: 4"
    assert FinalLineDecoder().parse(text, ALL) is Action.SLOWER


def test_ignores_numbers_later_on_the_line():
    assert FinalLineDecoder().parse("Final decision: 1. Lane 2 is busy", ALL) is Action.IDLE


def test_rejects_disagreeing_id_and_name():
    assert FinalLineDecoder().parse("Final decision: 3 (SLOWER)", ALL) is None


def test_rejects_unavailable_and_missing():
    d = FinalLineDecoder()
    assert d.parse("Final decision: 0", [Action.IDLE, Action.SLOWER]) is None
    assert d.parse("I would slow down a bit.", ALL) is None
    assert d.parse("", ALL) is None


def test_reask_then_fallback():
    d = FinalLineDecoder(max_reasks=1)
    calls = []

    def reask(reminder, choices):
        calls.append((reminder, choices))
        return "4"

    r = d.decode("no idea", [Action.IDLE, Action.SLOWER], reask)
    assert r.status is DecodeStatus.REASKED and r.action is Action.SLOWER
    assert calls[0][1] == ["1", "4"] and "1 (IDLE)" in calls[0][0]

    r = d.decode("no idea", [Action.IDLE, Action.FASTER], lambda m, c: "garbage")
    assert r.status is DecodeStatus.FALLBACK and r.action is Action.IDLE
    assert r.reask_texts == ["garbage"] and r.error


def test_fallback_prefers_slower_then_idle_and_survives_reask_errors():
    d = FinalLineDecoder(max_reasks=2)

    def boom(m, c):
        raise RuntimeError("server down")

    r = d.decode("??", [Action.IDLE, Action.SLOWER], boom)
    assert r.action is Action.SLOWER and r.status is DecodeStatus.FALLBACK
    assert "server down" in (r.error or "")
    assert d.decode("??", [Action.LANE_LEFT]).action is Action.LANE_LEFT


def test_no_reask_when_disabled():
    d = FinalLineDecoder(max_reasks=0)
    r = d.decode("??", ALL, lambda m, c: "1")
    assert r.status is DecodeStatus.FALLBACK and r.reask_texts == []


@settings(max_examples=300, deadline=None)
@given(
    text=st.text(),
    available=st.lists(st.sampled_from(ALL), min_size=1, max_size=5, unique=True),
    reply=st.one_of(st.none(), st.text()),
)
def test_any_text_gives_an_available_action(text, available, reply):
    d = FinalLineDecoder()
    reask = None if reply is None else (lambda m, c: reply)
    result = d.decode(text, available, reask)
    assert result.action in available
    assert isinstance(result.status, DecodeStatus)
