"""The DiLu driver as data: its LLM, its memory, its prompt style, its fast path and guard.

A `DriverSpec` is what `dilu.build.build_driver` turns into a `DriverAgent`. The command
line parses its flags into one, and an evaluation config's ``kind = "dilu"`` agent
becomes one (`dilu.eval.config.AgentSpec.driver`), so both build drivers the same way.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from dilu.fast_path import FastPath
from dilu.llm.specs import EmbeddedLLMSpec, LLMSpec
from dilu.prompt import PromptStyle
from dilu.teacher.wording import ReasoningStyle
from dilu.types import ExperienceKind

__all__ = ["DriverSpec", "GuardSpec", "MemorySpec", "SEED_MEMORY"]

SEED_MEMORY = "seed"
"""The memory source that stands for the experiences shipped with dilu."""


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MemorySpec(_Spec):
    """Which experiences a driver recalls from.

    Attributes:
        source: a saved store's folder, or ``"seed"`` for the shipped seed experiences.
        size: only the first ``size`` experiences (in insertion order, after ``kinds``);
            ``None`` for all of them.
        kinds: only experiences of these kinds.
        extra: after the first ``size``, also the next ``n`` experiences of each kind
            named, in insertion order: ``((SUCCESS, 12),)`` adds the 12 success memories
            that follow (the paper's reflection ablation adds success memories and
            corrections to 20 initial ones). Needs ``size``.
        mode: ``"copy"`` recalls from an in-memory copy of the chosen experiences, so
            the saved store is never touched (what evaluations do); ``"open"`` opens
            the store itself, all of it (what ``dilu drive`` does), so ``size`` and
            ``kinds`` must be left unset.
    """

    source: str = Field(min_length=1)
    size: int | None = Field(None, ge=0)
    kinds: tuple[ExperienceKind, ...] | None = None
    extra: tuple[tuple[ExperienceKind, int], ...] | None = None
    mode: Literal["copy", "open"] = "copy"

    @model_validator(mode="after")
    def _whole_when_opened(self) -> MemorySpec:
        if self.mode == "open" and (
            self.size is not None or self.kinds is not None or self.extra is not None
        ):
            raise ValueError(
                "an opened memory is the whole store: leave size, kinds and extra unset, or "
                "use mode='copy' to recall from part of it"
            )
        if self.extra is not None and self.size is None:
            raise ValueError(
                "extra experiences follow the first size ones: set size (the initial "
                "memories) as well"
            )
        return self


class GuardSpec(_Spec):
    """The safety guard a driver runs behind (`dilu.SafetyGuard`, judged by the teacher).

    Attributes:
        strict: also veto safe actions that fall short of the teacher's own margins.
        reasoning: how the judging teacher words its reasons (`TeacherDriver`
            ``reasoning``): the veto reasons in the records, and the reasoning of the
            corrections a learning run keeps from vetoes.
    """

    strict: bool = False
    reasoning: ReasoningStyle = "full"


class DriverSpec(_Spec):
    """A `DriverAgent` as data.

    Attributes:
        name: recorded with results; ``None`` is the agent's own default
            (``dilu-<model>-<k>shot``).
        llm: the model that reasons.
        memory: the experiences recalled; ``None`` drives zero-shot.
        few_shot: experiences recalled into each prompt.
        prompt: how the questions read.
        fast_path: act on close, agreeing recalled experiences without the LLM.
        safety: the safety guard, if any.
        sticky_margin: keep the previous prompt's examples within this margin
            (`DriverAgent` ``sticky_margin``).
        max_llm_failures: stop after this many decisions in a row fail the same way;
            ``None`` never stops.
    """

    name: str | None = None
    llm: LLMSpec = Field(default_factory=EmbeddedLLMSpec)
    memory: MemorySpec | None = None
    few_shot: int = Field(3, ge=0)
    prompt: PromptStyle = Field(default_factory=PromptStyle)
    fast_path: FastPath | None = None
    safety: GuardSpec | None = None
    sticky_margin: float | None = Field(None, ge=0.0, le=2.0)
    max_llm_failures: int | None = Field(3, ge=1)
