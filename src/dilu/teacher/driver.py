"""`TeacherDriver`: the rule-based expert driver, with car-following and MOBIL-style lane changes.

It drives as a baseline, judges whether an action is plainly unsafe (for safety
guards and for vetting LLM corrections), and writes step-by-step reasoning in the
DiLu style, so `dilu.reflect.teacher_reflector.TeacherReflector` can correct crashed
episodes with no LLM at all.
"""

from __future__ import annotations

import time
from dataclasses import replace

from dilu.errors import ConfigError
from dilu.policy import Policy
from dilu.teacher.forecast import ego_occupancy, ego_target_lane
from dilu.teacher.judge import (
    LANE_CHANGES,
    Analysis,
    Caution,
    Option,
    SafetyAssessment,
    assess_forecast,
    blocked,
    comfortable,
    expected,
    imposed_braking,
    leader,
    outruns_sight,
    prospect,
)
from dilu.teacher.params import TeacherParams
from dilu.teacher.wording import REASONING_STYLES, ReasoningStyle, write
from dilu.types import Action, Decision, DecisionPath, DecodeStatus, Scene

__all__ = ["TeacherDriver"]

_KEEP_ORDER = (Action.FASTER, Action.IDLE, Action.SLOWER)


class TeacherDriver(Policy):
    """A hand-written expert: keeps a safe headway, brakes early, changes lanes when it pays.

    Each decision forecasts every available action ``horizon_s`` seconds ahead
    (see `dilu.teacher.forecast`): the ego tracks the action's target speed for one
    decision, then brakes one level a second if it must; other vehicles keep their
    acceleration briefly (or brake as the IDM predicts when they follow too
    closely), then their speed, and finish the lane changes their headings show.
    The thresholds named below are fields of its `TeacherParams`.

    Rules, in order:

    1. Keeping the lane: accelerate if the forecast keeps a comfortable gap to
       whoever will be ahead (``comfort_gap_m`` + ``time_headway_s`` × speed + the
       distance needed to shed the closing speed at ``comfort_brake_mps2``) over
       ``comfort_horizon_s`` and, with ``sight_check``, the ego can still slow to
       its lowest speed within its view; else keep speed if the gap stays
       comfortable; else slow down.
    2. Changing lanes (in the spirit of MOBIL): only when not accelerating and not
       already changing lanes, when the forecast keeps ``lane_change_gap_m`` from
       every vehicle in both lanes (vehicles two lanes over included, and the new
       follower braking no harder than ``rear_brake_mps2``), and when the speed
       the new lane allows beats the current lane's by ``lane_gain_mps`` after a
       politeness charge of ``politeness`` × the braking imposed on the new
       follower.
    3. Leaving a blocked lane: when a vehicle ahead is slower than the ego's
       lowest speed level, the ego cannot stop behind it, so any plainly safe lane
       change into a lane that allows more is taken, tight gap or not.
    4. Safety first: when the lane-keeping choice is plainly unsafe (`assess`), a
       plainly safe lane change or any other plainly safe action replaces it; when
       nothing is safe, the action with the largest forecast gap.

    Args:
        params: its thresholds and forecast settings; ``TeacherParams()`` when ``None``.
            ``TeacherDriver(TeacherParams(min_gap_m=3.0))`` changes one.
        reasoning: how the written reasoning reads. ``"full"``: sentences, starting
            with the ego's lane and speed. ``"compact"``: the same judgements and
            numbers in one terse line per option, actions named by their labels
            (``IDLE``, ``LANE_LEFT``, ...) as compact scene descriptions list them;
            about half the tokens, so an LLM that copies the length of its few-shot
            examples generates about half as many. ``"brief"``: only the verdict on
            each option and the choice, on one line, with no numbers or reasons
            (about 30 tokens): the answer a distilled student learns to write when
            its question states the numbers (`dilu.distill`).

    Raises:
        ConfigError: ``reasoning`` is not one of the styles.
    """

    name = "teacher"

    def __init__(
        self, params: TeacherParams | None = None, *, reasoning: ReasoningStyle = "full"
    ) -> None:
        if reasoning not in REASONING_STYLES:
            raise ConfigError(
                f"TeacherDriver reasoning must be 'full', 'compact' or 'brief', got {reasoning!r}"
            )
        self.params = params if params is not None else TeacherParams()
        self.reasoning: ReasoningStyle = reasoning

    def __repr__(self) -> str:
        p = self.params
        return (
            f"TeacherDriver(time_headway_s={p.time_headway_s}, min_gap_m={p.min_gap_m}, "
            f"rear_brake_mps2={p.rear_brake_mps2}, lane_gain_mps={p.lane_gain_mps})"
        )

    # ------------------------------------------------------------------ public API

    def decide(self, scene: Scene) -> Decision:
        """Pick the teacher's action for ``scene``; the reasoning it wrote is the raw text."""
        started = time.perf_counter()
        analysis = self._analyse(scene)
        text = write(analysis, analysis.choice, self.reasoning, self.params)
        return Decision(
            action=analysis.choice,
            status=DecodeStatus.PARSED,
            path=DecisionPath.RULE,
            raw_text=text,
            latency_s=time.perf_counter() - started,
        )

    def assess(self, scene: Scene, action: Action) -> SafetyAssessment:
        """Judge whether executing ``action`` in ``scene`` is plainly unsafe.

        "Plainly unsafe" means: even braking one level a second from the next
        decision on, the forecast brings the ego within ``min_gap_m`` of a vehicle
        or below ``ttc_unsafe_s`` to collision; for a lane change, also a vehicle
        alongside or a new follower that would have to brake harder than
        ``rear_brake_mps2``. An action that is not available is reported unsafe.
        """
        action = Action(action)
        p = self.params
        lane, _ = ego_occupancy(scene, action, p.horizon_s, p.lane_change_s)
        if action not in scene.available_actions:
            return SafetyAssessment(
                action=action,
                lane=lane,
                safe=False,
                reason=f"{action.name} is not available here",
            )
        return assess_forecast(p, expected(p, scene), action)

    def caution(self, scene: Scene, action: Action) -> Caution | None:
        """Why a plainly safe ``action`` still falls short of the teacher's own margins.

        For FASTER and IDLE: the gap to the vehicle ahead would drop below the teacher's
        comfortable gap (``comfort_gap_m`` plus ``time_headway_s`` of speed, more when
        closing) while holding that speed, or accelerating would outrun its view. For a
        lane change: another vehicle might take the same gap. ``None`` when the action
        meets them, or is SLOWER (the way out, judged by `assess` alone). Actions that
        `assess` finds plainly unsafe are not its business: it returns ``None`` for them.
        The answer also names what the teacher would do instead (from the same analysis).
        """
        action = Action(action)
        if action is Action.SLOWER or action not in scene.available_actions:
            return None
        analysis = self._analyse(scene)
        opt = analysis.options.get(action)
        if opt is None or not opt.assessment.safe:
            return None
        reason = None
        if action in LANE_CHANGES:
            if opt.caution is not None and not opt.caution.safe:
                reason = f"another vehicle might take the same gap: {opt.caution.reason}"
        elif action is Action.FASTER and analysis.sight_limited:
            reason = (
                "accelerating would leave me unable to slow down within my "
                f"{self.params.perception_distance:.0f} m view"
            )
        elif not opt.comfortable:
            verb = "accelerating" if action is Action.FASTER else "keeping my speed"
            reason = f"{verb} would cut my headway below {self.params.time_headway_s:g} s"
        return None if reason is None else Caution(reason=reason, instead=analysis.choice)

    def explain(self, scene: Scene, action: Action) -> str:
        """Step-by-step reasoning for taking ``action`` in ``scene``, in the DiLu style.

        It says what is ahead in the ego's lane, whether keeping or raising the
        speed is safe, whether each adjacent lane is safe and worth it, and ends
        with the line ``Final decision: <id>``. For the teacher's own choice the
        judgements support the conclusion; for another action they say what the
        teacher thinks of it.
        """
        return write(self._analyse(scene), Action(action), self.reasoning, self.params)

    # ------------------------------------------------------------------ rules

    def _analyse(self, observed: Scene) -> Analysis:
        p = self.params
        scene = expected(p, observed)
        available = list(scene.available_actions) or [Action.IDLE]
        settling = ego_target_lane(scene)
        options: dict[Action, Option] = {}
        # The written reasoning quotes the assessments' reasons; compact text wants them short.
        brief = self.reasoning != "full"
        keep_prospect = prospect(p, scene, Action.IDLE)
        for action in available:
            assessment = assess_forecast(p, scene, action, brief=brief)
            is_comfortable = comfortable(p, scene, action, p.comfort_horizon_s)
            if action in LANE_CHANGES:
                lane_prospect = prospect(p, scene, action)
                gain = (
                    lane_prospect - keep_prospect - p.politeness * imposed_braking(p, scene, action)
                )
                caution = assess_forecast(p, scene, action, cautious=True, brief=brief)
                options[action] = Option(
                    action, assessment, is_comfortable, lane_prospect, gain, caution
                )
            else:
                options[action] = Option(action, assessment, is_comfortable, keep_prospect)
        sight_limited = False
        faster = options.get(Action.FASTER)
        if (
            p.sight_check
            and faster is not None
            and faster.comfortable
            and outruns_sight(p, scene, Action.FASTER)
        ):
            options[Action.FASTER] = replace(faster, comfortable=False)
            sight_limited = True
        keep = self._keep_choice(options)
        is_blocked = blocked(p, scene, Action.IDLE)
        choice = self._choose(scene, options, keep, settling, is_blocked)
        ahead = leader(p, scene, settling)
        return Analysis(scene, settling, ahead, options, keep, choice, is_blocked, sight_limited)

    @staticmethod
    def _keep_choice(options: dict[Action, Option]) -> Action:
        for action in _KEEP_ORDER:
            opt = options.get(action)
            if opt is not None and opt.comfortable and opt.assessment.safe:
                return action
        if Action.SLOWER in options:
            return Action.SLOWER
        return Action.IDLE if Action.IDLE in options else next(iter(options))

    def _choose(
        self,
        scene: Scene,
        options: dict[Action, Option],
        keep: Action,
        settling: int,
        blocked: bool,
    ) -> Action:
        settled = settling == scene.ego.lane and abs(scene.ego.heading) < 0.02
        changes = [
            options[a]
            for a in LANE_CHANGES
            if a in options
            and options[a].assessment.safe
            and options[a].assessment.lane != settling
        ]
        if settled and blocked:
            # Staying means stopping, which the lowest speed level cannot do: any
            # plainly safe change into a lane that allows more beats waiting.
            escapes = [o for o in changes if o.gain_mps > 0]
            if escapes:
                return max(escapes, key=lambda o: (o.cautious_safe, o.gain_mps, o.min_gap)).action
        if settled and keep is not Action.FASTER:
            worth = [
                o for o in changes if o.cautious_safe and o.gain_mps >= self.params.lane_gain_mps
            ]
            if worth:
                return max(worth, key=lambda o: (o.gain_mps, o.min_gap)).action
        if options[keep].assessment.safe:
            return keep
        if changes:
            return max(changes, key=lambda o: (o.cautious_safe, o.min_gap)).action
        safe = [o for o in options.values() if o.assessment.safe]
        if safe:
            order = {Action.SLOWER: 0, Action.IDLE: 1, Action.FASTER: 2}
            return min(safe, key=lambda o: order.get(o.action, 3)).action
        return max(options.values(), key=lambda o: o.min_gap).action
