"""How the teacher words its reasoning: the same verdicts on each option, in one of three styles.

`write` states what is ahead, what keeping the lane means, what each lane change means
and the conclusion, from the teacher's `Analysis`, and ends with the decision line.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

from dilu.decode import DECISION_PREFIX
from dilu.teacher.judge import LANE_CHANGES, Analysis
from dilu.teacher.params import TeacherParams
from dilu.types import Action

__all__ = ["REASONING_STYLES", "ReasoningStyle", "write"]

ReasoningStyle = Literal["full", "compact", "brief"]
"""How the teacher words its reasoning: sentences, a terse line per option, or verdicts only."""

REASONING_STYLES: tuple[ReasoningStyle, ...] = ("full", "compact", "brief")
"""Every reasoning style, fullest first."""

_VERB = {
    Action.LANE_LEFT: "change to the left lane",
    Action.IDLE: "keep my lane and speed",
    Action.LANE_RIGHT: "change to the right lane",
    Action.FASTER: "accelerate",
    Action.SLOWER: "slow down",
}

_Verdict = tuple[str, Mapping[str, object], str | None]
"""A verdict's kind, the values its wording needs, and the reason it gives (if any)."""


def write(analysis: Analysis, action: Action, style: ReasoningStyle, p: TeacherParams) -> str:
    """The reasoning for taking ``action``, in ``style``, ending with the decision line.

    What is ahead, keeping the lane, each lane change, the conclusion. Every style
    states the same verdicts (`_keep_verdict`, `_change_verdict`,
    `_conclusion_verdict`) in its own words (`_WORDS`). Full sentences start with
    the ego's lane and speed; compact lines leave those to the question; brief
    keeps only the verdicts, on one line.

    Args:
        analysis: the teacher's analysis of the scene.
        action: the action the reasoning concludes with (the teacher's choice, or
            another action it then says what it thinks of).
        style: the reasoning style.
        p: the teacher's parameters (the headway and view it quotes).
    """
    compact = style != "full"
    brief = style == "brief"
    words = _WORDS[style]
    said: set[str] = set()

    def say(verdict: _Verdict, **fields: object) -> str:
        kind, values, reason = verdict
        if reason is not None:
            values = {**values, "because": "" if brief else _because(reason, said, compact)}
        return words[kind].format(**values, **fields)

    if brief:
        lines = []
    elif compact:
        lines = [_ahead_compact(analysis, p)]
    else:
        lines = [_ego_sentence(analysis), _ahead_sentence(analysis, p)]
    first, then = _keep_verdict(analysis, p)
    keep = say(first)
    lines.append(keep if then is None else say(then, first=keep))
    for change in LANE_CHANGES:
        verdict = _change_verdict(analysis, change, p)
        if verdict is not None:
            side = "left" if change is Action.LANE_LEFT else "right"
            lines.append(say(verdict, side=side, label=change.name))
    verb = action.name if compact else _VERB[action]
    lines.append(say(_conclusion_verdict(analysis, action, said), verb=verb))
    if brief:
        lines = [" ".join(lines)]
    lines.append(f"{DECISION_PREFIX} {action.value}")
    return "\n".join(lines)


def _ego_sentence(analysis: Analysis) -> str:
    scene = analysis.scene
    ego = scene.ego
    text = f"I am in lane {ego.lane} of {scene.lanes_count} at {ego.speed:.1f} m/s."
    if analysis.lane != ego.lane:
        text += f" I am still moving into lane {analysis.lane}."
    return text


def _ahead_sentence(analysis: Analysis, p: TeacherParams) -> str:
    leader = analysis.leader
    ego = analysis.scene.ego
    if leader is None:
        return f"My lane is clear for {p.perception_distance:.0f} m ahead."
    blocked = (
        " My lane is blocked: a vehicle ahead is slower than my lowest speed."
        if analysis.blocked
        else ""
    )
    v = leader.vehicle
    where = "in my lane" if v.lane == analysis.lane else f"moving into my lane from lane {v.lane}"
    text = (
        f"Vehicle {v.id} is {max(float(leader.gaps[0]), 0):.0f} m ahead {where} "
        f"at {v.speed:.1f} m/s"
    )
    closing = ego.speed - v.speed
    if closing > 0.1:
        ttc = max(float(leader.gaps[0]), 0.0) / closing
        text += f", closing at {closing:.1f} m/s (time to collision {ttc:.1f} s)."
    else:
        text += ", not closing."
    return text + blocked


def _ahead_compact(analysis: Analysis, p: TeacherParams) -> str:
    ego = analysis.scene.ego
    moving = f"Moving into lane {analysis.lane}. " if analysis.lane != ego.lane else ""
    leader = analysis.leader
    if leader is None:
        return f"{moving}Ahead: clear for {p.perception_distance:.0f} m."
    v = leader.vehicle
    gap = max(float(leader.gaps[0]), 0.0)
    where = "" if v.lane == analysis.lane else f" moving in from lane {v.lane}"
    # Its speed is in the question; the bumper gap and how fast it closes are not.
    text = f"{moving}Ahead: vehicle {v.id}{where} at {gap:.0f} m"
    closing = ego.speed - v.speed
    if closing > 0.1:
        text += f", closing {closing:.1f} m/s, TTC {gap / closing:.1f} s."
    else:
        text += ", not closing."
    if analysis.blocked:
        text += " Blocked: it is slower than my lowest speed."
    return text


def _keep_verdict(analysis: Analysis, p: TeacherParams) -> tuple[_Verdict, _Verdict | None]:
    """What keeping the lane means; a second verdict when it takes two clauses."""
    opts = analysis.options
    common = {"headway": f"{p.time_headway_s:g} s", "view": p.perception_distance}
    faster = opts.get(Action.FASTER)
    idle = opts.get(Action.IDLE)
    slower = opts.get(Action.SLOWER)
    if faster is not None and faster.comfortable and faster.assessment.safe:
        return ("faster_safe", common, None), None
    if idle is not None and idle.comfortable and idle.assessment.safe:
        if faster is None:
            return ("top_speed_safe", common, None), None
        if analysis.sight_limited:
            return ("faster_outruns_sight", common, None), None
        return ("faster_headway", common, None), None
    if idle is not None and not idle.assessment.safe:
        first: _Verdict = ("idle_unsafe", common, idle.assessment.reason)
    elif faster is None:
        first = ("top_speed_headway", common, None)
    else:
        first = ("no_headway", common, None)
    if slower is not None and not slower.assessment.safe:
        return first, ("then_slower_unsafe", common, slower.assessment.reason)
    return first, ("then_slow_down", common, None)


def _change_verdict(analysis: Analysis, change: Action, p: TeacherParams) -> _Verdict | None:
    """What changing lane to one side means; ``None`` where there is no lane."""
    scene = analysis.scene
    target = analysis.lane + (-1 if change is Action.LANE_LEFT else 1)
    if not 0 <= target < scene.lanes_count:
        return None
    opt = analysis.options.get(change)
    if opt is None:
        return ("change_impossible", {}, None)
    a = opt.assessment
    if not a.safe:
        return ("change_unsafe", {}, a.reason)
    if analysis.lane != scene.ego.lane or abs(scene.ego.heading) >= 0.02:
        return ("change_wait", {}, None)
    lanes = {
        "target": target,
        "prospect": opt.prospect_mps,
        "here": analysis.options[analysis.keep].prospect_mps,
    }
    if analysis.blocked and opt.gain_mps > 0:
        return ("change_unblocks", lanes, None)
    if not opt.cautious_safe and opt.caution is not None:
        return ("change_risky", {}, opt.caution.reason)
    if opt.gain_mps >= p.lane_gain_mps and analysis.keep is not Action.FASTER:
        return ("change_gains", lanes, None)
    return ("change_gains_little", {}, None)


def _conclusion_verdict(analysis: Analysis, action: Action, said: set[str]) -> _Verdict:
    opt = analysis.options.get(action)
    name = {"name": action.name}
    if opt is None:
        return ("chosen_unavailable", name, None)
    if not opt.assessment.safe:
        if action is analysis.choice:
            return ("chosen_least_risky", name, None)
        if opt.assessment.reason in said:
            return ("chosen_unsafe_again", name, None)
        return ("chosen_unsafe", {**name, "reason": opt.assessment.reason}, None)
    return ("chosen", name, None)


_WORDS: dict[str, dict[str, str]] = {
    "full": {
        "faster_safe": "Accelerating keeps a safe gap.",
        "top_speed_safe": "I am at my top speed, and keeping it is safe.",
        "faster_outruns_sight": (
            "Accelerating would leave me unable to slow down within my {view:.0f} m view; "
            "keeping my speed is safe."
        ),
        "faster_headway": (
            "Accelerating would cut my headway below {headway}; keeping my speed is safe."
        ),
        "idle_unsafe": "Keeping my speed is unsafe{because}",
        "top_speed_headway": "Keeping my top speed would cut my headway below {headway}",
        "no_headway": "Neither accelerating nor keeping my speed leaves a {headway} headway",
        "then_slower_unsafe": "{first}; even slowing down is unsafe{because}.",
        "then_slow_down": "{first}, so staying in my lane means slowing down.",
        "change_impossible": "Changing {side} is not possible now.",
        "change_unsafe": "Changing {side} is unsafe{because}.",
        "change_wait": "Changing {side} must wait until my current lane change ends.",
        "change_unblocks": (
            "Changing {side} is possible, and lane {target} allows {prospect:.1f} m/s."
        ),
        "change_risky": "Changing {side} is risky{because}.",
        "change_gains": (
            "Changing {side} is safe and lane {target} allows {prospect:.1f} m/s "
            "against {here:.1f} m/s here."
        ),
        "change_gains_little": "Changing {side} is safe but gains too little.",
        "chosen_unavailable": "{name} is not available, yet I choose it.",
        "chosen_least_risky": "Every option is risky; {verb} leaves the most room, so I do.",
        "chosen_unsafe_again": "So I {verb}, although that is unsafe.",
        "chosen_unsafe": "So I {verb}, although {reason}.",
        "chosen": "So I {verb}.",
    },
    "compact": {
        "faster_safe": "FASTER: keeps a safe gap.",
        "top_speed_safe": "Top speed; IDLE: safe.",
        "faster_outruns_sight": (
            "FASTER: could not slow down within my {view:.0f} m view. IDLE: safe."
        ),
        "faster_headway": "FASTER: headway under {headway}. IDLE: safe.",
        "idle_unsafe": "IDLE: unsafe{because}",
        "top_speed_headway": "IDLE at top speed: headway under {headway}",
        "no_headway": "FASTER, IDLE: headway under {headway}",
        "then_slower_unsafe": "{first}. SLOWER: unsafe{because}.",
        "then_slow_down": "{first}; staying means SLOWER.",
        "change_impossible": "{label}: not possible now.",
        "change_unsafe": "{label}: unsafe{because}.",
        "change_wait": "{label}: wait until my lane change ends.",
        "change_unblocks": "{label}: possible, lane {target} allows {prospect:.1f} m/s.",
        "change_risky": "{label}: risky{because}.",
        "change_gains": (
            "{label}: safe, lane {target} allows {prospect:.1f} against {here:.1f} m/s."
        ),
        "change_gains_little": "{label}: safe, gains too little.",
        "chosen_unavailable": "{name} is not available, yet I choose it.",
        "chosen_least_risky": "All risky; {name} leaves the most room.",
        "chosen_unsafe_again": "So {name}, although unsafe.",
        "chosen_unsafe": "So {name}, although {reason}.",
        "chosen": "So {name}.",
    },
    "brief": {
        "faster_safe": "FASTER safe.",
        "top_speed_safe": "Top speed, IDLE safe.",
        "faster_outruns_sight": "FASTER outruns my view, IDLE safe.",
        "faster_headway": "FASTER too close, IDLE safe.",
        "idle_unsafe": "IDLE unsafe",
        "top_speed_headway": "IDLE too close",
        "no_headway": "FASTER and IDLE too close",
        "then_slower_unsafe": "{first}, SLOWER unsafe too.",
        "then_slow_down": "{first}, so SLOWER.",
        "change_impossible": "{label} impossible.",
        "change_unsafe": "{label} unsafe.",
        "change_wait": "{label} waits.",
        "change_unblocks": "{label} unblocks.",
        "change_risky": "{label} risky.",
        "change_gains": "{label} gains.",
        "change_gains_little": "{label} gains little.",
        "chosen_unavailable": "{name} unavailable, yet chosen.",
        "chosen_least_risky": "All risky; {name} leaves most room.",
        "chosen_unsafe_again": "So {name}, though unsafe.",
        "chosen_unsafe": "So {name}, though unsafe.",
        "chosen": "So {name}.",
    },
}
"""How each verdict is said in each reasoning style."""


def _because(reason: str, said: set[str], compact: bool) -> str:
    """The reason the first time it is given, a back-reference to it after."""
    if reason in said:
        return ", same reason" if compact else " for the same reason"
    said.add(reason)
    return f", {reason}" if compact else f": {reason}"
