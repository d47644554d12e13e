"""Plain, typed, serialisable records that flow through the DiLu loop.

Every record is a pydantic model, so it round-trips through JSON
(``model_dump_json`` / ``model_validate_json``) and is safe to log or store.
None of them holds a simulator object.
"""

from __future__ import annotations

import enum
import html
import math
import uuid
from collections.abc import Sequence
from datetime import datetime, timezone
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

__all__ = [
    "Action",
    "Completion",
    "Decision",
    "DecisionPath",
    "DecodeStatus",
    "EpisodeOutcome",
    "EpisodeResult",
    "Experience",
    "ExperienceKind",
    "GenerationSettings",
    "Message",
    "Provenance",
    "Recall",
    "Scene",
    "ScenarioText",
    "StepRecord",
    "VehicleState",
    "new_id",
]


def new_id() -> str:
    """Return a fresh random identifier (32 hex characters)."""
    return uuid.uuid4().hex


def _now() -> datetime:
    return datetime.now(timezone.utc)


class Action(enum.IntEnum):
    """A meta-action, numbered as highway-env's ``DiscreteMetaAction``."""

    LANE_LEFT = 0
    IDLE = 1
    LANE_RIGHT = 2
    FASTER = 3
    SLOWER = 4

    @property
    def label(self) -> str:
        """Short upper-case name used in prompts, e.g. ``"LANE_LEFT"``."""
        return self.name

    @property
    def meaning(self) -> str:
        """What the action does, in plain words."""
        return _ACTION_MEANINGS[self]

    @classmethod
    def from_label(cls, text: str) -> Action:
        """Return the action whose name or id is ``text`` (case-insensitive).

        Raises:
            ValueError: ``text`` names no action.
        """
        t = text.strip().upper().replace(" ", "_").replace("-", "_")
        if t.isdigit() and int(t) in cls._value2member_map_:
            return cls(int(t))
        if t in cls.__members__:
            return cls[t]
        raise ValueError(f"{text!r} is not an action; use one of {[a.name for a in cls]} or 0-4")


_ACTION_MEANINGS = {
    Action.LANE_LEFT: "change to the lane on the left",
    Action.IDLE: "keep the current lane and speed",
    Action.LANE_RIGHT: "change to the lane on the right",
    Action.FASTER: "accelerate to the next speed level",
    Action.SLOWER: "decelerate to the next lower speed level",
}


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=False)


class VehicleState(_Record):
    """One vehicle at one instant, in road coordinates.

    Attributes:
        id: identifier, stable within an episode and unique among its vehicles.
        lane: lane number, 0 is the leftmost lane.
        x: longitudinal position along the road (m).
        y: lateral position (m), growing to the right.
        speed: speed (m/s).
        heading: heading angle (rad), 0 along the road.
        acceleration: last commanded longitudinal acceleration (m/s²).
        length: vehicle length (m).
        width: vehicle width (m).
        crashed: whether the vehicle has collided.
    """

    id: int
    lane: int
    x: float
    y: float
    speed: float
    heading: float = 0.0
    acceleration: float = 0.0
    length: float = 5.0
    width: float = 2.0
    crashed: bool = False


class Scene(_Record):
    """A simulator-neutral snapshot of the road around the ego vehicle.

    Attributes:
        step: decision index within the episode (0 at reset).
        time: simulated time (s).
        lanes_count: number of lanes, lane 0 being the leftmost.
        lane_width: lane width (m).
        ego: the vehicle the agent drives.
        others: every other vehicle the environment exposes.
        available_actions: the meta-actions the ego may take now.
        speed_levels: the ego's target-speed levels (m/s), slowest first; empty if unknown.
        ego_speed_level: index of the ego's current target speed in ``speed_levels``.
    """

    step: int = 0
    time: float = 0.0
    lanes_count: int
    lane_width: float = 4.0
    ego: VehicleState
    others: list[VehicleState] = Field(default_factory=list)
    available_actions: list[Action]
    speed_levels: list[float] = Field(default_factory=list)
    ego_speed_level: int | None = None


class ScenarioText(_Record):
    """What a `Descriptor` makes of a scene.

    Attributes:
        description: the full plain-language scenario shown to the LLM.
        actions: the available actions, with ids and meanings, as prompt text.
        key: the text a text embedder sees when this scenario is stored or recalled;
            compact enough to fit the embedder's window.
    """

    description: str
    actions: str
    key: str


class Message(_Record):
    """One chat message."""

    role: Literal["system", "user", "assistant"]
    content: str


class GenerationSettings(_Record):
    """Per-call generation options; ``None`` means the client's own default.

    Checked on creation: a value out of range, an empty ``choices`` list or both
    ``choices`` and ``json_schema`` is refused with a `pydantic.ValidationError` that
    names the field and says what it must be.

    Attributes:
        max_tokens: most tokens to generate, at least 1.
        temperature: sampling temperature, 0 (greedy) or more.
        stop: strings that end generation.
        choices: when set, the whole answer must be exactly one of these strings
            (at least one, none empty). Backends that can constrain decoding (a
            llama.cpp grammar, vLLM guided choice) enforce it; others receive it as
            an instruction only.
        json_schema: when set, ask for a JSON answer matching this schema
            (structured output) where the backend supports it. Not together with
            ``choices``.
    """

    max_tokens: int | None = None
    temperature: float | None = None
    stop: list[str] | None = None
    choices: list[str] | None = None
    json_schema: dict[str, Any] | None = None

    @field_validator("max_tokens")
    @classmethod
    def _at_least_one_token(cls, value: int | None) -> int | None:
        if value is not None and value < 1:
            raise ValueError(f"max_tokens must be at least 1, got {value}")
        return value

    @field_validator("temperature")
    @classmethod
    def _temperature_in_range(cls, value: float | None) -> float | None:
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise ValueError(f"temperature must be 0 or more, got {value}")
        return value

    @field_validator("choices")
    @classmethod
    def _some_choices(cls, value: list[str] | None) -> list[str] | None:
        if value is not None and (not value or not all(value)):
            raise ValueError(
                f"choices must be a non-empty list of non-empty answers, got {value!r}; "
                "pass None for a free answer"
            )
        return value

    @model_validator(mode="after")
    def _choices_or_schema(self) -> GenerationSettings:
        if self.choices is not None and self.json_schema is not None:
            raise ValueError(
                "set either choices or json_schema, not both: an answer cannot be one "
                "of a few strings and a JSON object at once"
            )
        return self


class Completion(_Record):
    """An LLM's answer to one request.

    Attributes:
        text: the generated text.
        model: the model that produced it.
        prompt_tokens: tokens in the prompt (as the backend counted them).
        completion_tokens: tokens generated.
        latency_s: wall-clock time of the request, retries included.
        prompt_seconds: time spent processing the prompt, where the backend reports it.
        cached_prompt_tokens: prompt tokens reused from a cache, where reported.
        finish_reason: why generation stopped (``stop``, ``length``...), if known.
    """

    text: str
    model: str = ""
    prompt_tokens: int = 0
    completion_tokens: int = 0
    latency_s: float = 0.0
    prompt_seconds: float | None = None
    cached_prompt_tokens: int | None = None
    finish_reason: str | None = None


class DecodeStatus(str, enum.Enum):
    """How an action was obtained from the LLM's text."""

    PARSED = "parsed"
    REASKED = "reasked"
    FALLBACK = "fallback"


class DecisionPath(str, enum.Enum):
    """Which part of the agent made a decision."""

    LLM = "llm"
    """The LLM reasoned about the scene."""
    MEMORY = "memory"
    """Close, agreeing experiences decided without asking the LLM (the fast path)."""
    RULE = "rule"
    """A hand-written rule decided (the teacher, a constant baseline)."""


class Decision(_Record):
    """One decision of the agent, with everything needed to audit it.

    Attributes:
        action: the action to execute (always among the available ones).
        proposed_action: the action before any safety check replaced it.
        status: how the action came out of the LLM text.
        path: which part of the agent decided.
        scenario: the scene as the agent's descriptor put it, if it described it.
        prompt: the messages sent to the LLM (empty if the LLM was not asked).
        raw_text: the LLM's first answer.
        reask_texts: answers to re-asks, in order.
        recalled_ids: ids of the experiences placed in the prompt, in prompt order.
        recalled_scores: their similarity scores.
        latency_s: wall-clock time of the whole decision.
        prompt_tokens: prompt tokens over all LLM calls of this decision.
        completion_tokens: completion tokens over all LLM calls.
        llm_calls: how many LLM requests were made.
        timings: seconds per stage (describe, recall, prompt, llm, decode...).
        vetoed: whether a safety check replaced the proposed action.
        veto_reason: why, if it did.
        error: what went wrong, if the LLM failed and a fallback was used.
    """

    action: Action
    proposed_action: Action | None = None
    status: DecodeStatus
    path: DecisionPath = DecisionPath.LLM
    scenario: ScenarioText | None = None
    prompt: list[Message] = Field(default_factory=list)
    raw_text: str = ""
    reask_texts: list[str] = Field(default_factory=list)
    recalled_ids: list[str] = Field(default_factory=list)
    recalled_scores: list[float] = Field(default_factory=list)
    latency_s: float = 0.0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    llm_calls: int = 0
    timings: dict[str, float] = Field(default_factory=dict)
    vetoed: bool = False
    veto_reason: str | None = None
    error: str | None = None


class ExperienceKind(str, enum.Enum):
    """Where an experience came from in the learning process."""

    SEED = "seed"
    SUCCESS = "success"
    CORRECTION = "correction"


class Provenance(_Record):
    """Where and how an experience was made.

    Attributes:
        source: what produced it: ``seed``, ``episode``, ``reflection``, ``teacher``,
            ``trajectory``, ``safety-veto`` or ``import``.
        created_at: when it was made (UTC).
        episode_id: the episode it was taken from.
        seed: that episode's environment seed.
        frame: the decision index within that episode.
        setting: the environment setting name.
        model: the model (LLM or teacher) that wrote the reasoning.
        dataset: for trajectory data, the dataset name.
        recording: for trajectory data, the recording id.
        track: for trajectory data, the ego track id.
        note: free text.
        reviewed_by: the person who last reviewed or edited it (``dilu view``).
        reviewed_at: when they did (UTC).
    """

    source: str
    created_at: datetime = Field(default_factory=_now)
    episode_id: str | None = None
    seed: int | None = None
    frame: int | None = None
    setting: str | None = None
    model: str | None = None
    dataset: str | None = None
    recording: str | None = None
    track: int | None = None
    note: str | None = None
    reviewed_by: str | None = None
    reviewed_at: datetime | None = None


class Experience(_Record):
    """One memory: a scenario (the key) and the reasoning and decision (the value).

    Attributes:
        id: unique identifier.
        key: the text the text embedder sees (from `ScenarioText.key`).
        scenario: the full scenario description the reasoning refers to.
        actions: the available-actions text of that scenario.
        reasoning: step-by-step reasoning that leads to ``action``.
        action: the decision, as it should be taken.
        kind: seed, success or correction.
        scene: the scene itself, for embedders that work from numbers.
        lesson: for corrections, the lesson for the future.
        provenance: where and how it was made.
    """

    id: str = Field(default_factory=new_id)
    key: str
    scenario: str
    actions: str = ""
    reasoning: str
    action: Action
    kind: ExperienceKind
    scene: Scene | None = None
    lesson: str | None = None
    provenance: Provenance


class Recall(_Record):
    """An experience returned by a memory search, with its similarity score."""

    experience: Experience
    score: float


class StepRecord(_Record):
    """One decision and what the environment did with it.

    Attributes:
        step: decision index (0 is the first decision).
        scene: the scene the decision was made in.
        decision: the decision.
        reward: the environment's reward for the step.
        crashed: whether the ego crashed during the step.
        env_seconds: time the environment took to step.
    """

    step: int
    scene: Scene
    decision: Decision
    reward: float = 0.0
    crashed: bool = False
    env_seconds: float = 0.0


class EpisodeOutcome(str, enum.Enum):
    """How an episode ended."""

    COMPLETED = "completed"
    """The episode ran its full duration with no collision."""
    COLLISION = "collision"
    """The ego crashed."""
    STOPPED = "stopped"
    """The caller's step limit was reached before the episode's duration."""
    ERROR = "error"
    """An exception stopped the episode; see ``EpisodeResult.error``."""


class EpisodeResult(_Record):
    """Everything about one episode.

    Attributes:
        episode_id: unique identifier.
        seed: the environment seed.
        setting: the environment setting name.
        steps: every decision, in order.
        success_steps: decisions completed before the first collision.
        crashed: whether the ego crashed.
        outcome: how the episode ended.
        error: the error message, when ``outcome`` is ``ERROR``.
        wall_seconds: wall-clock duration of the episode.
        started_at: when it started (UTC).
    """

    episode_id: str = Field(default_factory=new_id)
    seed: int | None
    setting: str
    steps: list[StepRecord] = Field(default_factory=list)
    success_steps: int = 0
    crashed: bool = False
    outcome: EpisodeOutcome
    error: str | None = None
    wall_seconds: float = 0.0
    started_at: datetime = Field(default_factory=_now)

    @property
    def succeeded(self) -> bool:
        """True when the episode ran its whole duration without a collision."""
        return self.outcome is EpisodeOutcome.COMPLETED

    def actions(self) -> Sequence[Action]:
        """The executed actions, in order."""
        return [s.decision.action for s in self.steps]

    def _repr_html_(self) -> str:
        # A notebook shows this table for a bare ``result``: one row per decision, the
        # reasoning cut to one line (hover for the whole text), every value escaped.
        def cell(value: object, title: str | None = None, right: bool = False) -> str:
            style = ' style="text-align:right"' if right else ""
            tip = f' title="{html.escape(title)}"' if title else ""
            return f"<td{style}{tip}>{html.escape(str(value))}</td>"

        rows = []
        for s in self.steps:
            d = s.decision
            text = " ".join(d.raw_text.split())
            excerpt = text if len(text) <= 80 else text[:79] + "…"
            rows.append(
                "<tr>"
                + cell(s.step, right=True)
                + cell(d.action.name)
                + cell(d.status.value + (" (vetoed)" if d.vetoed else ""))
                + cell(f"{s.scene.ego.speed:.1f}", right=True)
                + cell(s.scene.ego.lane, right=True)
                + cell(f"{d.latency_s:.2f}", right=True)
                + cell("yes" if s.crashed else "")
                + cell(excerpt, title=d.raw_text or None)
                + "</tr>"
            )
        header = "".join(
            f"<th>{h}</th>"
            for h in (
                "step",
                "action",
                "decode",
                "speed (m/s)",
                "lane",
                "latency (s)",
                "crash",
                "reasoning",
            )
        )
        summary = html.escape(
            f"seed={self.seed} · setting={self.setting} · outcome={self.outcome.value} · "
            f"success_steps={self.success_steps} · {self.wall_seconds:.1f} s"
        )
        error = f"<p>error: {html.escape(self.error)}</p>" if self.error else ""
        return (
            f"<p><b>Episode</b> {summary}</p>{error}"
            f"<table><thead><tr>{header}</tr></thead><tbody>{''.join(rows)}</tbody></table>"
        )
