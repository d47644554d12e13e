"""Per-episode evaluation records, the protocol's metrics over them, and the typed report.

An `EpisodeRecord` is what one JSON line of an evaluation holds; `EvaluationReport`
aggregates records per agent and setting into the metrics of docs/protocol.md, and the
safety exposure of docs/evaluation.md, and renders them as markdown tables or pandas
DataFrames.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Sequence
from datetime import datetime
from statistics import NormalDist
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from dilu.describe.neighbours import find_neighbours
from dilu.errors import MissingDependencyError
from dilu.types import (
    Action,
    DecisionPath,
    DecodeStatus,
    EpisodeOutcome,
    EpisodeResult,
    Scene,
    StepRecord,
)

if TYPE_CHECKING:
    import pandas as pd

    from dilu.config import HighwaySetting

__all__ = [
    "HARD_BRAKE_MPS2",
    "HEADWAY_LIMIT_S",
    "LEADER_RANGE_M",
    "SCENE_DECIMALS",
    "TIMING_DECIMALS",
    "TTC_LIMIT_S",
    "VOLATILE_FIELDS",
    "AgentInfo",
    "Detail",
    "EpisodeKey",
    "EpisodeRecord",
    "EvaluationReport",
    "Exposure",
    "Quartiles",
    "Summary",
    "compact_episode",
    "fingerprint",
    "format_cell",
    "summarise",
    "task_fingerprint",
]

Detail = Literal["full", "compact", "summary"]
"""How much of each episode a record keeps.

``full``: the whole `EpisodeResult`. ``compact`` (default): the episode without the
prompt messages of each decision (they are rebuilt from the scenario text and the
recalled ids, and are most of the size), its scenes' numbers rounded to
`SCENE_DECIMALS` places and its clocks to `TIMING_DECIMALS` (`compact_episode`).
``summary``: no steps, only the per-decision series the metrics need.
"""

SCENE_DECIMALS = 3
"""Decimal places a compact record keeps of a scene's numbers: 1 mm, 1 mm/s, 1 mrad.

highway-env's positions carry 15 digits, which are most of a record's compressed size;
a replay is compared with the record to 0.01 (`dilu.view.replay.POSITION_TOLERANCE`).
"""

TIMING_DECIMALS = 4
"""Decimal places (0.1 ms) a compact record keeps of a step's clocks: the environment's
seconds, the decision's latency and its timings. The record's own ``latency_s`` series
keeps every digit."""

EpisodeKey = tuple[str, str, int]
"""What identifies an episode within an evaluation: (agent, setting, seed)."""

VOLATILE_FIELDS: tuple[str, ...] = (
    "episode_id",
    "started_at",
    "wall_seconds",
    "latency_s",
    "episode.episode_id",
    "episode.started_at",
    "episode.wall_seconds",
    "episode.steps[].env_seconds",
    "episode.steps[].decision.latency_s",
    "episode.steps[].decision.timings",
)
"""Record fields that differ between two runs of the same episode: ids, clocks, timings.

Everything else in a record must be identical for the same agent spec, setting, seed
and scripted (or otherwise deterministic) model, whichever runner ran it; see
`EpisodeRecord.comparable`.
"""


TTC_LIMIT_S = 2.0
"""A decision is exposed when its time to collision with the leader is below this (s)."""

HEADWAY_LIMIT_S = 1.0
"""A decision is exposed when its time headway to the leader (gap / ego speed) is below this (s)."""

HARD_BRAKE_MPS2 = 3.0
"""A hard brake: the ego's mean deceleration between two decisions above this (m/s²)."""

LEADER_RANGE_M = 100.0
"""How far ahead (centre to centre, m) a vehicle in the ego's lane counts as its leader."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Exposure(_Model):
    """How much one episode exposed the ego to risk, from its per-decision series.

    Attributes:
        decisions: decisions counted.
        ttc_under: decisions whose time to collision with the leader (the nearest
            vehicle ahead in the ego's lane, gap over closing speed) was below
            `TTC_LIMIT_S`; a leader that is not closing in is not a risk.
        headway_under: decisions whose time headway to the leader (bumper-to-bumper
            gap over the ego's speed) was below `HEADWAY_LIMIT_S`.
        hard_brakes: intervals between consecutive decisions in which the ego's speed
            fell faster than `HARD_BRAKE_MPS2` on average.
        distance_m: how far the ego moved along the road from its first decision to
            its last.
    """

    decisions: int
    ttc_under: int
    headway_under: int
    hard_brakes: int
    distance_m: float


def _leader_series(
    scenes: Sequence[Scene],
) -> tuple[list[float], list[float], list[float | None], list[float | None]]:
    """Each scene's time, ego position, and gap and closing speed to the leader, if any."""
    times, positions = [], []
    gaps: list[float | None] = []
    closing: list[float | None] = []
    for scene in scenes:
        leader = find_neighbours(scene, LEADER_RANGE_M)["ahead"]
        times.append(scene.time)
        positions.append(scene.ego.x)
        gaps.append(leader.gap_m if leader is not None else None)
        closing.append(leader.closing_speed_mps if leader is not None else None)
    return times, positions, gaps, closing


def _exposure(
    speeds: Sequence[float],
    times: Sequence[float],
    positions: Sequence[float],
    gaps: Sequence[float | None],
    closing: Sequence[float | None],
) -> Exposure:
    ttc_under = headway_under = 0
    for speed, gap, rate in zip(speeds, gaps, closing, strict=True):
        if gap is None:
            continue
        # Compared as products so that a stopped ego or a leader not closing in needs no
        # division: TTC = max(gap, 0) / closing, headway = gap / speed.
        if rate is not None and rate > 0 and max(gap, 0.0) < TTC_LIMIT_S * rate:
            ttc_under += 1
        if gap < HEADWAY_LIMIT_S * max(speed, 0.0):
            headway_under += 1
    hard_brakes = 0
    for i in range(1, len(speeds)):
        dt = times[i] - times[i - 1]
        if dt > 0 and (speeds[i - 1] - speeds[i]) / dt > HARD_BRAKE_MPS2:
            hard_brakes += 1
    distance = positions[-1] - positions[0] if positions else 0.0
    return Exposure(
        decisions=len(speeds),
        ttc_under=ttc_under,
        headway_under=headway_under,
        hard_brakes=hard_brakes,
        distance_m=distance,
    )


class AgentInfo(_Model):
    """What an evaluated agent is, as the report and the plots group it.

    Attributes:
        name: unique name within an evaluation.
        kind: ``idle``, ``teacher``, ``rl``, ``dilu`` or ``custom``.
        model: the LLM (or RL model file) behind it, if any.
        memory_size: experiences in its memory (0 for zero-shot), if it has one.
        shots: experiences recalled per decision, if it recalls.
        fingerprint: a hash of the agent's full specification; two records with the
            same name but different fingerprints come from different agents.
    """

    name: str
    kind: str = "custom"
    model: str | None = None
    memory_size: int | None = None
    shots: int | None = None
    fingerprint: str | None = None


class EpisodeRecord(_Model):
    """One evaluated episode: what ran, how it ended and the series the metrics need.

    Attributes:
        agent: the agent that drove.
        setting: the setting name.
        env_id: the highway-env id it ran on (``highway-v0`` is the protocol).
        seed: the environment seed.
        max_steps: the caller's decision limit, if any.
        task_fingerprint: a hash of everything that determines the episode (agent
            spec, full setting, seed, limit, detail); resuming checks it.
        episode_id: the episode's id.
        outcome: how it ended.
        success_steps: decisions completed before the first collision.
        decisions: decisions made.
        crashed: whether the ego crashed.
        error: the error that stopped it, if one did.
        actions: the executed actions.
        speeds: the ego's speed (m/s) at each decision.
        lanes: the ego's lane at each decision.
        latency_s: each decision's wall-clock latency.
        prompt_tokens: each decision's prompt tokens.
        completion_tokens: each decision's completion tokens.
        statuses: how each decision's action was decoded.
        paths: which part of the agent made each decision.
        times: the simulated time (s) at each decision; ``None`` in records written
            before dilu kept it (as for the three series below).
        positions: the ego's position along the road (m) at each decision.
        leader_gaps: the bumper-to-bumper gap (m) to the leader, the nearest vehicle
            ahead in the ego's lane within `LEADER_RANGE_M`, at each decision;
            ``None`` for a decision with no leader.
        leader_closing: how fast that gap closed (m/s, negative when opening) at each
            decision; ``None`` for a decision with no leader.
        vetoed: how many decisions a safety check replaced.
        wall_seconds: the episode's wall-clock duration.
        started_at: when it started (UTC).
        video: the episode's video file, relative to the output directory, if one was made.
        episode: the episode itself, at the requested `Detail`.
        copied_from: where the record was copied from (``DIR`` and the agent's name
            there, ``DIR:NAME``) when ``dilu eval --reuse-from`` found the same episode of
            the same agent in another run; ``None`` for an episode run here.
    """

    agent: AgentInfo
    setting: str
    env_id: str
    seed: int
    max_steps: int | None = None
    task_fingerprint: str
    episode_id: str
    outcome: EpisodeOutcome
    success_steps: int
    decisions: int
    crashed: bool
    error: str | None = None
    actions: list[Action] = Field(default_factory=list)
    speeds: list[float] = Field(default_factory=list)
    lanes: list[int] = Field(default_factory=list)
    latency_s: list[float] = Field(default_factory=list)
    prompt_tokens: list[int] = Field(default_factory=list)
    completion_tokens: list[int] = Field(default_factory=list)
    statuses: list[DecodeStatus] = Field(default_factory=list)
    paths: list[DecisionPath] = Field(default_factory=list)
    times: list[float] | None = None
    positions: list[float] | None = None
    leader_gaps: list[float | None] | None = None
    leader_closing: list[float | None] | None = None
    vetoed: int = 0
    wall_seconds: float = 0.0
    started_at: datetime
    video: str | None = None
    episode: EpisodeResult | None = None
    copied_from: str | None = None

    @classmethod
    def from_episode(
        cls,
        result: EpisodeResult,
        *,
        agent: AgentInfo,
        setting: str | None = None,
        env_id: str,
        seed: int,
        max_steps: int | None,
        task_fingerprint: str,
        detail: Detail = "compact",
    ) -> EpisodeRecord:
        """Summarise one episode into a record, keeping as much of it as ``detail`` says.

        ``setting`` names the setting (default: the name the environment recorded).
        """
        steps = result.steps
        kept: EpisodeResult | None
        if detail == "summary":
            kept = None
        elif detail == "compact":
            kept = compact_episode(result)
        else:
            kept = result
        times, positions, gaps, closing = _leader_series([s.scene for s in steps])
        return cls(
            agent=agent,
            setting=setting if setting is not None else result.setting,
            env_id=env_id,
            seed=seed,
            max_steps=max_steps,
            task_fingerprint=task_fingerprint,
            episode_id=result.episode_id,
            outcome=result.outcome,
            success_steps=result.success_steps,
            decisions=len(steps),
            crashed=result.crashed,
            error=result.error,
            actions=[s.decision.action for s in steps],
            speeds=[s.scene.ego.speed for s in steps],
            lanes=[s.scene.ego.lane for s in steps],
            latency_s=[s.decision.latency_s for s in steps],
            prompt_tokens=[s.decision.prompt_tokens for s in steps],
            completion_tokens=[s.decision.completion_tokens for s in steps],
            statuses=[s.decision.status for s in steps],
            paths=[s.decision.path for s in steps],
            times=times,
            positions=positions,
            leader_gaps=gaps,
            leader_closing=closing,
            vetoed=sum(1 for s in steps if s.decision.vetoed),
            wall_seconds=result.wall_seconds,
            started_at=result.started_at,
            episode=kept,
        )

    def compacted(self) -> EpisodeRecord:
        """This record as a compact record is written now (see `Detail`).

        The kept episode goes through `compact_episode`. A record written before records
        kept the leader series (``times``, ``positions``, ``leader_gaps``,
        ``leader_closing``) gets them first, from the episode's unrounded scenes, so its
        safety exposure stays what it was. Nothing else changes.
        """
        if self.episode is None:
            return self
        update: dict[str, Any] = {"episode": compact_episode(self.episode)}
        steps = self.episode.steps
        series = (self.times, self.positions, self.leader_gaps, self.leader_closing)
        if any(x is None for x in series) and len(steps) == self.decisions:
            times, positions, gaps, closing = _leader_series([s.scene for s in steps])
            update.update(
                times=times, positions=positions, leader_gaps=gaps, leader_closing=closing
            )
        return self.model_copy(update=update)

    @property
    def key(self) -> EpisodeKey:
        """(agent name, setting, seed): unique within an evaluation."""
        return (self.agent.name, self.setting, self.seed)

    @property
    def succeeded(self) -> bool:
        """Whether the episode ran its whole duration without a collision."""
        return self.outcome is EpisodeOutcome.COMPLETED

    @property
    def lane_changes(self) -> int:
        """Executed lane changes (LANE_LEFT or LANE_RIGHT decisions)."""
        return sum(1 for a in self.actions if a in (Action.LANE_LEFT, Action.LANE_RIGHT))

    @property
    def mean_speed(self) -> float | None:
        """The ego's mean speed over its decisions (m/s), or ``None`` with no decisions."""
        return float(np.mean(self.speeds)) if self.speeds else None

    def exposure(self) -> Exposure | None:
        """The episode's safety exposure, or ``None`` when the record cannot tell.

        Records keep the series it needs. For a record written before they did, it is
        computed from the scenes of the kept episode; a record with neither (detail
        ``summary``) gives ``None``: unknown, never zero.
        """
        times, positions = self.times, self.positions
        gaps, closing = self.leader_gaps, self.leader_closing
        if times is not None and positions is not None and gaps is not None and closing is not None:
            n = len(self.speeds)
            if n == self.decisions and all(len(x) == n for x in (times, positions, gaps, closing)):
                return _exposure(self.speeds, times, positions, gaps, closing)
        steps: list[StepRecord] | None = self.episode.steps if self.episode else None
        if steps is not None and len(steps) == self.decisions:
            speeds = [s.scene.ego.speed for s in steps]
            return _exposure(speeds, *_leader_series([s.scene for s in steps]))
        if self.decisions == 0:
            return _exposure([], [], [], [], [])
        return None

    def comparable(self) -> dict[str, Any]:
        """The record as JSON data without the `VOLATILE_FIELDS`.

        Two runs of the same episode with a deterministic model give equal results.
        """
        data = self.model_dump(mode="json")
        for field in ("episode_id", "started_at", "wall_seconds", "latency_s"):
            data.pop(field, None)
        episode = data.get("episode")
        if isinstance(episode, dict):
            for field in ("episode_id", "started_at", "wall_seconds"):
                episode.pop(field, None)
            for step in episode.get("steps", []):
                step.pop("env_seconds", None)
                step["decision"].pop("latency_s", None)
                step["decision"].pop("timings", None)
        return data


def compact_episode(result: EpisodeResult) -> EpisodeResult:
    """``result`` as a compact record keeps it (see `Detail`); ``result`` is not changed.

    Each decision's prompt messages are dropped, every number of each scene is rounded
    to `SCENE_DECIMALS` places and the step's clocks to `TIMING_DECIMALS`. Applying it
    twice gives what applying it once gives.
    """
    kept = result.model_copy(deep=True)
    for step in kept.steps:
        step.decision.prompt = []
        step.scene = type(step.scene).model_validate(
            _rounded(step.scene.model_dump(), SCENE_DECIMALS)
        )
        step.env_seconds = round(step.env_seconds, TIMING_DECIMALS)
        step.decision.latency_s = round(step.decision.latency_s, TIMING_DECIMALS)
        step.decision.timings = _rounded(step.decision.timings, TIMING_DECIMALS)
    return kept


def _rounded(data: Any, decimals: int) -> Any:
    """``data`` with every float in it (in dicts, lists and tuples) rounded."""
    if isinstance(data, float):
        return round(data, decimals)
    if isinstance(data, dict):
        return {key: _rounded(value, decimals) for key, value in data.items()}
    if isinstance(data, list | tuple):
        return type(data)(_rounded(value, decimals) for value in data)
    return data


class Quartiles(_Model):
    """The five-number summary of a sample (numpy's linear-interpolation percentiles)."""

    min: float
    q1: float
    median: float
    q3: float
    max: float

    @classmethod
    def of(cls, values: Sequence[float]) -> Quartiles | None:
        """The summary of ``values``, or ``None`` when there are none."""
        if not values:
            return None
        q = np.percentile(np.asarray(values, dtype=float), [0, 25, 50, 75, 100])
        return cls(min=q[0], q1=q[1], median=q[2], q3=q[3], max=q[4])

    def __str__(self) -> str:
        return " / ".join(f"{v:g}" for v in (self.min, self.q1, self.median, self.q3, self.max))


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a success rate of ``successes`` in ``n`` episodes.

    Unlike the normal approximation it stays inside [0, 1] and is not empty at 0 or ``n``
    successes, which matters at the protocol's 17 episodes per setting: 3 of 17 is
    18 % with a 95 % interval of about 6 to 41 %.

    Args:
        successes: episodes that succeeded, 0 to ``n``.
        n: episodes, at least 1.
        confidence: the interval's coverage, strictly between 0 and 1.

    Raises:
        ValueError: ``n`` below 1, ``successes`` outside 0..``n``, or ``confidence`` outside
            (0, 1).
    """
    if n < 1:
        raise ValueError(f"wilson_interval() needs at least one episode, got n={n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be between 0 and n={n}, got {successes}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be strictly between 0 and 1, got {confidence}")
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / n
    denominator = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denominator
    # Clamp the rounding at the ends: 0 successes give exactly 0, n give exactly 1.
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


class Summary(_Model):
    """The protocol's metrics for one agent on one setting.

    Rates are shares of all episodes, errored ones included (an error is never a
    success). Latency percentiles and token means are over all decisions.

    Attributes:
        agent: the agent.
        setting: the setting name.
        env_id: the highway-env id (several if the records mix them, comma-joined).
        episodes: episodes aggregated.
        errors: episodes stopped by an exception.
        success_steps: five-number summary of success steps.
        success_rate: share of episodes completed without collision.
        success_low, success_high: the 95 % Wilson score interval of ``success_rate``
            (`wilson_interval`); with 17 episodes it is 18 to 43 points wide.
        collision_rate: share of episodes that ended in a collision.
        mean_speed: mean over episodes of the ego's mean speed (m/s).
        lane_changes: mean lane changes per episode.
        decisions: decisions over all episodes.
        latency_p50: median decision latency (s); ``None`` when the policy does not
            time its decisions (they all record 0).
        latency_p95: 95th-percentile decision latency (s), likewise.
        prompt_tokens: mean prompt tokens per decision.
        completion_tokens: mean completion tokens per decision.
        parsed: decisions whose action parsed from the first answer.
        reasked: decisions that needed a re-ask.
        fallback: decisions that fell back to the safe default.
        vetoed: decisions a safety check replaced.
        memory_path: decisions taken by the memory fast path without the LLM.
        ttc_under_2s: share of decisions whose time to collision with the leader was
            below `TTC_LIMIT_S` (see `Exposure`); ``None`` when unknown.
        headway_under_1s: share of decisions whose time headway to the leader was below
            `HEADWAY_LIMIT_S`; ``None`` when unknown.
        hard_brakes: hard brakes over all episodes (`HARD_BRAKE_MPS2`); ``None`` when
            unknown.
        distance_m: mean distance travelled per episode (m); ``None`` when unknown.
            The four safety fields are unknown when any record of the group is (see
            `EpisodeRecord.exposure`), so a share never leaves episodes out silently.
    """

    agent: AgentInfo
    setting: str
    env_id: str
    episodes: int
    errors: int
    success_steps: Quartiles | None
    success_rate: float
    success_low: float
    success_high: float
    collision_rate: float
    mean_speed: float | None
    lane_changes: float
    decisions: int
    latency_p50: float | None
    latency_p95: float | None
    prompt_tokens: float | None
    completion_tokens: float | None
    parsed: int
    reasked: int
    fallback: int
    vetoed: int
    memory_path: int
    ttc_under_2s: float | None = None
    headway_under_1s: float | None = None
    hard_brakes: int | None = None
    distance_m: float | None = None


def summarise(records: Sequence[EpisodeRecord]) -> Summary:
    """Aggregate the records of one agent on one setting.

    Raises:
        ValueError: ``records`` is empty or mixes agents or settings.
    """
    if not records:
        raise ValueError("summarise() needs at least one record")
    first = records[0]
    if any(r.agent.name != first.agent.name or r.setting != first.setting for r in records):
        raise ValueError("summarise() takes the records of one agent on one setting")
    n = len(records)
    # Policies that do not time their decisions record 0: report "not measured".
    latencies = [x for r in records for x in r.latency_s]
    timed = any(x > 0 for x in latencies)
    prompt = [x for r in records for x in r.prompt_tokens]
    completion = [x for r in records for x in r.completion_tokens]
    statuses = [s for r in records for s in r.statuses]
    speeds = [s for s in (r.mean_speed for r in records) if s is not None]
    successes = sum(1 for r in records if r.succeeded)
    low, high = wilson_interval(successes, n)
    exposures = [r.exposure() for r in records]
    known = [e for e in exposures if e is not None] if None not in exposures else []
    exposed = sum(e.decisions for e in known)
    return Summary(
        agent=first.agent,
        setting=first.setting,
        env_id=",".join(sorted({r.env_id for r in records})),
        episodes=n,
        errors=sum(1 for r in records if r.outcome is EpisodeOutcome.ERROR),
        success_steps=Quartiles.of([r.success_steps for r in records]),
        success_rate=successes / n,
        success_low=low,
        success_high=high,
        collision_rate=sum(1 for r in records if r.crashed) / n,
        mean_speed=float(np.mean(speeds)) if speeds else None,
        lane_changes=float(np.mean([r.lane_changes for r in records])),
        decisions=len(latencies),
        latency_p50=float(np.percentile(latencies, 50)) if timed else None,
        latency_p95=float(np.percentile(latencies, 95)) if timed else None,
        prompt_tokens=float(np.mean(prompt)) if prompt else None,
        completion_tokens=float(np.mean(completion)) if completion else None,
        parsed=statuses.count(DecodeStatus.PARSED),
        reasked=statuses.count(DecodeStatus.REASKED),
        fallback=statuses.count(DecodeStatus.FALLBACK),
        vetoed=sum(r.vetoed for r in records),
        memory_path=sum(1 for r in records for p in r.paths if p is DecisionPath.MEMORY),
        ttc_under_2s=sum(e.ttc_under for e in known) / exposed if exposed else None,
        headway_under_1s=sum(e.headway_under for e in known) / exposed if exposed else None,
        hard_brakes=sum(e.hard_brakes for e in known) if known else None,
        distance_m=float(np.mean([e.distance_m for e in known])) if known else None,
    )


def format_cell(value: float | None, spec: str) -> str:
    """``value`` formatted with ``spec`` for a table, or a dash when missing or not finite."""
    return "–" if value is None or not math.isfinite(value) else format(value, spec)


class EvaluationReport(_Model):
    """The records of an evaluation and their per-agent, per-setting metrics.

    Records are kept in task order (agents, then settings, then seeds, as requested),
    whatever order the runner finished them in.

    Attributes:
        records: one per episode.
        notes: plain statements about the run a reader must know, e.g. a baseline
            that was left out and why.
    """

    records: list[EpisodeRecord] = Field(default_factory=list)
    notes: list[str] = Field(default_factory=list)

    @property
    def agents(self) -> list[str]:
        """Agent names, in order of first appearance."""
        return list(dict.fromkeys(r.agent.name for r in self.records))

    @property
    def settings(self) -> list[str]:
        """Setting names, in order of first appearance."""
        return list(dict.fromkeys(r.setting for r in self.records))

    def select(self, agent: str | None = None, setting: str | None = None) -> list[EpisodeRecord]:
        """The records of one agent and/or one setting, in order."""
        return [
            r
            for r in self.records
            if (agent is None or r.agent.name == agent)
            and (setting is None or r.setting == setting)
        ]

    def summaries(self) -> list[Summary]:
        """The metrics of every (agent, setting) pair, agents first, in record order."""
        out = []
        for agent in self.agents:
            for setting in self.settings:
                records = self.select(agent, setting)
                if records:
                    out.append(summarise(records))
        return out

    def summary(self, agent: str, setting: str) -> Summary:
        """The metrics of one agent on one setting.

        Raises:
            KeyError: the report has no such episodes.
        """
        records = self.select(agent, setting)
        if not records:
            raise KeyError(
                f"no episodes of agent {agent!r} on {setting!r}; "
                f"agents: {self.agents}, settings: {self.settings}"
            )
        return summarise(records)

    def to_dataframe(self) -> pd.DataFrame:
        """One row per episode: agent, setting, seed, outcome and per-episode metrics.

        The safety columns (``ttc_under_2s``, ``headway_under_1s``: shares of the
        episode's decisions; ``hard_brakes``; ``distance_m``) are empty where the record
        cannot tell (`EpisodeRecord.exposure`).

        Raises:
            MissingDependencyError: pandas is not installed.
        """
        pd = _pandas()
        rows = [
            {
                "agent": r.agent.name,
                "kind": r.agent.kind,
                "memory_size": r.agent.memory_size,
                "shots": r.agent.shots,
                "setting": r.setting,
                "env_id": r.env_id,
                "seed": r.seed,
                "outcome": r.outcome.value,
                "success_steps": r.success_steps,
                "succeeded": r.succeeded,
                "crashed": r.crashed,
                "decisions": r.decisions,
                "mean_speed": r.mean_speed,
                "lane_changes": r.lane_changes,
                "latency_p50": float(np.median(r.latency_s)) if r.latency_s else None,
                "prompt_tokens": sum(r.prompt_tokens),
                "completion_tokens": sum(r.completion_tokens),
                "fallbacks": r.statuses.count(DecodeStatus.FALLBACK),
                "error": r.error,
                "wall_seconds": r.wall_seconds,
                **_exposure_columns(r.exposure()),
            }
            for r in self.records
        ]
        return pd.DataFrame(rows)

    def summary_dataframe(self) -> pd.DataFrame:
        """One row per (agent, setting) with every metric of `Summary`, flattened.

        Raises:
            MissingDependencyError: pandas is not installed.
        """
        pd = _pandas()
        rows = []
        for s in self.summaries():
            row = s.model_dump(exclude={"agent", "success_steps"})
            row = {"agent": s.agent.name, **row}
            q = s.success_steps
            for name in ("min", "q1", "median", "q3", "max"):
                row[f"ss_{name}"] = getattr(q, name) if q is not None else None
            rows.append(row)
        return pd.DataFrame(rows)

    def to_markdown(self) -> str:
        """The metrics as a markdown table, one row per (agent, setting), notes below.

        A last column, vetoed / fast path, appears when any agent had a safety veto or a
        fast-path decision. A second table gives the safety exposure, one row per
        (setting, agent), so that agents on one setting sit together; ``–`` marks what
        the records cannot tell.
        """
        summaries = self.summaries()
        guarded = any(s.vetoed or s.memory_path for s in summaries)
        header = (
            "| agent | setting | episodes | SR | SS min / Q1 / median / Q3 / max | collisions "
            "| speed (m/s) | lane changes | latency p50 / p95 (s) | tokens in / out "
            "| parsed / reasked / fallback |" + (" vetoed / fast path |" if guarded else "")
        )
        columns = 12 if guarded else 11
        lines = [header, "|" + "---|" * columns]
        for s in summaries:
            setting = s.setting if s.env_id == "highway-v0" else f"{s.setting} ({s.env_id})"
            episodes = str(s.episodes) + (f" ({s.errors} errors)" if s.errors else "")
            lines.append(
                f"| {s.agent.name} | {setting} | {episodes} | {s.success_rate:.0%} "
                f"| {s.success_steps if s.success_steps else '–'} | {s.collision_rate:.0%} "
                f"| {format_cell(s.mean_speed, '.1f')} | {s.lane_changes:.1f} "
                f"| {format_cell(s.latency_p50, '.2f')} / {format_cell(s.latency_p95, '.2f')} "
                f"| {format_cell(s.prompt_tokens, '.0f')} "
                f"/ {format_cell(s.completion_tokens, '.0f')} "
                f"| {s.parsed} / {s.reasked} / {s.fallback} |"
                + (f" {s.vetoed} / {s.memory_path} |" if guarded else "")
            )
        if not summaries:
            lines.append("| (no episodes) |" + " |" * 10)
        text = "\n".join(lines) + "\n"
        if summaries:
            text += "\n" + _exposure_table(summaries)
        if self.notes:
            text += "\n" + "\n".join(f"- {note}" for note in self.notes) + "\n"
        return text

    def to_json(self) -> str:
        """The report (records and summaries) as indented JSON."""
        data = {
            "summaries": [s.model_dump(mode="json") for s in self.summaries()],
            "notes": self.notes,
            "records": [r.model_dump(mode="json") for r in self.records],
        }
        return json.dumps(data, indent=2) + "\n"

    @classmethod
    def from_records(
        cls, records: Iterable[EpisodeRecord], notes: Iterable[str] = ()
    ) -> EvaluationReport:
        """A report of ``records`` (kept in the order given)."""
        return cls(records=list(records), notes=list(notes))

    def _repr_markdown_(self) -> str:
        return self.to_markdown()


def _exposure_columns(exposure: Exposure | None) -> dict[str, float | int | None]:
    if exposure is None:
        return dict.fromkeys(("ttc_under_2s", "headway_under_1s", "hard_brakes", "distance_m"))
    n = exposure.decisions
    return {
        "ttc_under_2s": exposure.ttc_under / n if n else None,
        "headway_under_1s": exposure.headway_under / n if n else None,
        "hard_brakes": exposure.hard_brakes,
        "distance_m": exposure.distance_m,
    }


def _exposure_table(summaries: Sequence[Summary]) -> str:
    """The safety exposure of each (setting, agent) as a markdown table."""
    ttc, headway = f"TTC < {TTC_LIMIT_S:g} s", f"headway < {HEADWAY_LIMIT_S:g} s"
    lines = [
        f"| setting | agent | decisions | {ttc} | {headway} | hard brakes "
        "| distance / episode (m) |",
        "|" + "---|" * 7,
    ]
    settings = list(dict.fromkeys(s.setting for s in summaries))
    for setting in settings:
        for s in (x for x in summaries if x.setting == setting):
            brakes = "–" if s.hard_brakes is None else str(s.hard_brakes)
            lines.append(
                f"| {s.setting} | {s.agent.name} | {s.decisions} "
                f"| {format_cell(s.ttc_under_2s, '.1%')} "
                f"| {format_cell(s.headway_under_1s, '.1%')} "
                f"| {brakes} | {format_cell(s.distance_m, '.0f')} |"
            )
    return "\n".join(lines) + "\n"


def fingerprint(data: Any) -> str:
    """A short, stable hash of JSON-serialisable ``data``."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def task_fingerprint(
    info: AgentInfo, setting: HighwaySetting, seed: int, max_steps: int | None, detail: Detail
) -> str:
    """The hash of everything that determines one episode (`EpisodeRecord.task_fingerprint`)."""
    return fingerprint(
        {
            "agent": info.model_dump(mode="json"),
            "setting": setting.model_dump(mode="json"),
            "seed": seed,
            "max_steps": max_steps,
            "detail": detail,
        }
    )


def _pandas() -> Any:
    try:
        import pandas as pd
    except ImportError as exc:
        raise MissingDependencyError("pandas", "plots", "EvaluationReport DataFrames") from exc
    return pd
