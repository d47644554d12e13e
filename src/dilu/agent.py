"""`DriverAgent`: the DiLu loop of describe, recall, reason and decode, composed from its parts."""

from __future__ import annotations

import logging
import time
from collections.abc import Collection, Sequence
from typing import TYPE_CHECKING

import numpy as np

from dilu.decode import ActionDecoder, FinalLineDecoder
from dilu.describe.base import Descriptor
from dilu.episode import StepCallback, run_episode
from dilu.errors import ConfigError, LLMAuthError, LLMError, LLMUnavailableError
from dilu.fast_path import FastPath
from dilu.llm.base import LLMClient
from dilu.memory.base import MemoryStore
from dilu.policy import Policy
from dilu.prompt import PromptBuilder, PromptStyle
from dilu.safety import SafetyGuard
from dilu.types import (
    Completion,
    Decision,
    DecisionPath,
    DecodeStatus,
    EpisodeResult,
    Experience,
    GenerationSettings,
    Message,
    Recall,
    Scene,
)

if TYPE_CHECKING:
    from dilu.envs.base import Environment

__all__ = ["DriverAgent", "sticky_shots"]

logger = logging.getLogger(__name__)

_REASK_SETTINGS = GenerationSettings(max_tokens=4, temperature=0.0)


class DriverAgent(Policy):
    """An LLM driver that recalls similar experiences and reasons before each decision.

    Every component is injected and has a default; replace any one without touching
    the others. The agent holds no global state, so several can live side by side.

    Args:
        llm: the chat model that reasons.
        memory: the experience store to recall from; ``None`` drives zero-shot.
        descriptor: scene-to-text; defaults to the `HighwayDescriptor` that ``prompt``
            describes.
        decoder: text-to-action; defaults to `FinalLineDecoder` (one re-ask, then slow down).
        few_shot: how many experiences to recall into each prompt.
        prompt: how the questions read (description style, risk facts, intention, shot
            order); `PromptStyle()` when ``None``. It makes the descriptor, the prompt
            builder and ``redescribe_examples``, so it goes without ``descriptor`` and
            ``prompt_builder``.
        prompt_builder: the prompt layout; defaults to the `PromptBuilder` that ``prompt``
            describes.
        generation: generation settings of the reasoning call.
        min_recall_score: ignore recalled experiences scoring below this.
        fast_path: act directly on close, agreeing experiences without asking the LLM;
            ``True`` uses `FastPath()` defaults. Off by default.
        safety: veto plainly unsafe actions with a physics check before they run;
            ``True`` uses `SafetyGuard()` (the teacher's tests). Off by default.
        sticky_margin: keep the examples of the LLM's previous prompt in this
            episode while each still scores within this margin of the ``few_shot``-th
            best recalled experience (cosine similarity; 0.05 is a small step), filling
            the other places with the best new ones. Consecutive scenes then share
            their examples more often, so the LLM's cache of the previous prompt covers
            more of the next one (fewer prompt tokens to process), for a slightly less
            similar example now and then. Candidates come from the ``2 * few_shot``
            nearest. ``None`` (default): always the ``few_shot`` nearest.
        redescribe_examples: show each recalled experience that carries its scene
            as ``descriptor`` words it now, instead of the text stored with it, so
            the examples and the question read alike (for example when the
            descriptor is compact and the memory was written in full sentences).
            The stored reasoning and decision are shown unchanged. ``None`` (default):
            on for the compact and brief prompt styles, off for full.
        max_llm_failures: stop, raising `LLMUnavailableError`, once this many decisions
            in a row (across episodes) have failed with the same kind of `LLMError`; an
            `LLMAuthError` stops at once. A decision whose LLM call fails takes the
            decoder's fallback action, so a run against a dead server or with a wrong
            key would otherwise drive every episode on it and measure nothing.
            ``None`` never stops. Default 3.
        name: recorded with results; defaults to ``dilu-<model>-<k>shot``.

    Raises:
        ConfigError: an argument is out of range, ``llm`` is not an `LLMClient`, or
            ``prompt`` comes with a ``descriptor`` or ``prompt_builder``.
    """

    def __init__(
        self,
        llm: LLMClient,
        memory: MemoryStore | None = None,
        *,
        descriptor: Descriptor | None = None,
        decoder: ActionDecoder | None = None,
        few_shot: int = 3,
        prompt: PromptStyle | None = None,
        prompt_builder: PromptBuilder | None = None,
        generation: GenerationSettings | None = None,
        min_recall_score: float | None = None,
        fast_path: FastPath | bool | None = None,
        safety: SafetyGuard | bool | None = None,
        sticky_margin: float | None = None,
        redescribe_examples: bool | None = None,
        max_llm_failures: int | None = 3,
        name: str | None = None,
    ) -> None:
        if few_shot < 0:
            raise ConfigError(f"few_shot must be >= 0, got {few_shot}")
        if not isinstance(llm, LLMClient):
            raise ConfigError(
                f"llm must be an LLMClient, got {type(llm).__name__}; wrap your model in a "
                "subclass of dilu.LLMClient (see docs/interfaces/llm.md)"
            )
        if sticky_margin is not None and not 0.0 <= sticky_margin <= 2.0:
            raise ConfigError(
                f"sticky_margin must be a similarity margin between 0 and 2, got "
                f"{sticky_margin}; 0.05 keeps an earlier example that is nearly as similar"
            )
        if max_llm_failures is not None and max_llm_failures < 1:
            raise ConfigError(
                f"max_llm_failures must be at least 1, got {max_llm_failures}; "
                "None never stops on LLM failures"
            )
        if prompt is not None and (descriptor is not None or prompt_builder is not None):
            raise ConfigError(
                "prompt=PromptStyle(...) makes the descriptor and the prompt builder; pass "
                "either prompt or descriptor/prompt_builder, not both"
            )
        style = prompt if prompt is not None else PromptStyle()
        if descriptor is None:
            from dilu.describe.highway import HighwayDescriptor

            descriptor = HighwayDescriptor(risk_facts=style.risk_facts, style=style.description)
        self.llm = llm
        self.memory = memory
        self.descriptor = descriptor
        self.decoder = decoder if decoder is not None else FinalLineDecoder()
        self.few_shot = few_shot
        self.prompt_builder = (
            prompt_builder
            if prompt_builder is not None
            else PromptBuilder(
                system_prompt=style.system_prompt,
                intention=style.intention,
                shot_order=style.shot_order,
                lessons=style.lessons,
            )
        )
        self.generation = generation
        self.min_recall_score = min_recall_score
        self.fast_path = FastPath() if fast_path is True else (fast_path or None)
        self.safety = SafetyGuard() if safety is True else (safety or None)
        self.sticky_margin = sticky_margin
        self.redescribe_examples = (
            style.redescribes_examples if redescribe_examples is None else redescribe_examples
        )
        self.max_llm_failures = max_llm_failures
        self._shown: frozenset[str] = frozenset()
        self._failure_kind: type[LLMError] | None = None
        self._failures = 0
        self.name = name or f"dilu-{llm.model_name}-{few_shot if memory else 0}shot"

    @property
    def intention(self) -> str:
        """The driving intention stated in every question."""
        return self.prompt_builder.intention

    def recall(self, scene: Scene, key: str) -> list[Recall]:
        """The experiences recalled for a scene, most similar first.

        With the fast path on, at least its ``min_agree`` experiences are recalled;
        with a ``sticky_margin``, twice ``few_shot`` (the candidates for the examples).
        """
        k = self.few_shot * (2 if self.sticky_margin is not None else 1)
        if self.fast_path is not None:
            k = max(k, self.fast_path.min_agree)
        if self.memory is None or k == 0 or len(self.memory) == 0:
            return []
        return self.memory.search(key, k, scene=scene, min_score=self.min_recall_score)

    def prompt(self, scene: Scene) -> list[Message]:
        """The messages the LLM would be sent for ``scene`` now: described, recalled, laid out.

        The same steps as `decide` on its LLM path, without asking the LLM and without
        moving the per-episode state (the examples last shown, for ``sticky_margin``).
        Distillation datasets (`dilu.distill`) use it so that a student is trained on
        exactly the questions this agent asks.
        """
        text = self.descriptor.describe(scene)
        recalled = self._shots(self.recall(scene, text.key))
        return self.prompt_builder.build(text, self.examples(recalled))

    def decide(self, scene: Scene) -> Decision:
        """Describe ``scene``, recall, ask the LLM and decode its answer.

        A failed LLM call (timeout, refused request) or a bad answer takes the
        decoder's fallback action, and the error is recorded in the decision.

        Raises:
            LLMUnavailableError: this decision's LLM call failed like the ones of the
                ``max_llm_failures - 1`` decisions before it (or was refused as
                unauthorised): the run should stop.
        """
        started = time.perf_counter()
        timings: dict[str, float] = {}

        t = time.perf_counter()
        text = self.descriptor.describe(scene)
        timings["describe"] = time.perf_counter() - t

        t = time.perf_counter()
        recalled = self.recall(scene, text.key)
        timings["recall"] = time.perf_counter() - t

        if self.fast_path is not None:
            familiar = self.fast_path.choose(recalled, scene.available_actions)
            if familiar is not None:
                top = recalled[0].experience
                return self._guarded(
                    scene,
                    Decision(
                        action=familiar,
                        status=DecodeStatus.PARSED,
                        path=DecisionPath.MEMORY,
                        scenario=text,
                        raw_text=top.reasoning,
                        recalled_ids=[r.experience.id for r in recalled],
                        recalled_scores=[r.score for r in recalled],
                        timings=timings,
                    ),
                    started,
                )
        recalled = self._shots(recalled)

        t = time.perf_counter()
        messages = self.prompt_builder.build(text, self.examples(recalled))
        timings["prompt"] = time.perf_counter() - t
        self._shown = frozenset(r.experience.id for r in recalled)

        completions: list[Completion] = []
        error: str | None = None
        raw = ""
        t = time.perf_counter()
        try:
            first = self.llm.complete(messages, self.generation)
            completions.append(first)
            raw = first.text
            self._failure_kind, self._failures = None, 0
        except LLMError as exc:
            error = f"{type(exc).__name__}: {exc}"
            self._count_failure(exc)
            logger.warning("LLM call failed, falling back: %s", error)
        timings["llm"] = time.perf_counter() - t

        t = time.perf_counter()
        if error is None:

            def reask(reminder: str, choices: list[str]) -> str:
                followup = [
                    *messages,
                    Message(role="assistant", content=raw),
                    Message(role="user", content=reminder),
                ]
                settings = _REASK_SETTINGS.model_copy(update={"choices": choices})
                completion = self.llm.complete(followup, settings)
                completions.append(completion)
                return completion.text

            result = self.decoder.decode(raw, scene.available_actions, reask)
            error = result.error if result.status is DecodeStatus.FALLBACK else None
        else:
            result = self.decoder.decode("", scene.available_actions, None)
        timings["decode"] = time.perf_counter() - t - sum(c.latency_s for c in completions[1:])
        _add_llm_timings(timings, completions)

        decision = Decision(
            action=result.action,
            status=result.status,
            path=DecisionPath.LLM,
            scenario=text,
            prompt=messages,
            raw_text=raw,
            reask_texts=result.reask_texts,
            recalled_ids=[r.experience.id for r in recalled],
            recalled_scores=[r.score for r in recalled],
            prompt_tokens=sum(c.prompt_tokens for c in completions),
            completion_tokens=sum(c.completion_tokens for c in completions),
            llm_calls=len(completions) + (1 if not completions and error else 0),
            timings=timings,
            error=error,
        )
        return self._guarded(scene, decision, started)

    def reset(self) -> None:
        """Start an episode: no examples shown yet (see ``sticky_margin``)."""
        self._shown = frozenset()

    def _count_failure(self, exc: LLMError) -> None:
        """Count a failed reasoning call; raise once the LLM looks unusable."""
        kind = type(exc)
        said = " ".join(str(exc).split())
        self._failures = self._failures + 1 if kind is self._failure_kind else 1
        self._failure_kind = kind
        if self.max_llm_failures is None:
            return
        if isinstance(exc, LLMAuthError):
            raise LLMUnavailableError(
                f"the LLM refused the credentials ({kind.__name__}: {said}); the run stops, "
                "since every request would be refused",
                kind=kind.__name__,
                failures=self._failures,
            ) from exc
        if self._failures >= self.max_llm_failures:
            raise LLMUnavailableError(
                f"the LLM failed {self._failures} decisions in a row with {kind.__name__} "
                f"(last: {said}); the run stops rather than drive on the fallback action. "
                "Check the model or server, or allow more failures in a row "
                "(max_llm_failures, --max-llm-failures)",
                kind=kind.__name__,
                failures=self._failures,
            ) from exc

    def _shots(self, recalled: Sequence[Recall]) -> list[Recall]:
        """The recalled experiences the prompt shows, most similar first."""
        if self.sticky_margin is None:
            return list(recalled[: self.few_shot])
        return sticky_shots(recalled, self._shown, self.few_shot, self.sticky_margin)

    def examples(self, recalled: Sequence[Recall]) -> list[Experience]:
        """The recalled experiences as the prompt shows them."""
        shown = [r.experience for r in recalled]
        if not self.redescribe_examples:
            return shown
        out = []
        for exp in shown:
            if exp.scene is not None:
                text = self.descriptor.describe(exp.scene)
                exp = exp.model_copy(update={"scenario": text.description, "actions": text.actions})
            out.append(exp)
        return out

    def _guarded(self, scene: Scene, decision: Decision, started: float) -> Decision:
        """Apply the safety guard, if any, and stamp the total latency."""
        if self.safety is not None:
            t = time.perf_counter()
            veto = self.safety.review(scene, decision.action)
            decision.timings["safety"] = time.perf_counter() - t
            if veto is not None:
                decision.proposed_action = veto.proposed
                decision.action = veto.replacement
                decision.vetoed = True
                decision.veto_reason = veto.reason
        decision.latency_s = time.perf_counter() - started
        return decision

    def run_episode(
        self,
        env: Environment,
        seed: int | None = None,
        *,
        max_steps: int | None = None,
        on_step: StepCallback | None = None,
        frames: list[np.ndarray] | None = None,
    ) -> EpisodeResult:
        """Drive one episode; see `dilu.episode.run_episode`."""
        return run_episode(self, env, seed, max_steps=max_steps, on_step=on_step, frames=frames)


def sticky_shots(
    recalled: Sequence[Recall], shown: Collection[str], k: int, margin: float
) -> list[Recall]:
    """The ``k`` examples to show, keeping those ``shown`` last time that are nearly as similar.

    Of ``recalled`` (most similar first), the experiences whose ids are in ``shown``
    and whose score is at least the ``k``-th best score minus ``margin`` stay (at
    most ``k``); the most similar others fill the remaining places. The result is
    most similar first. With nothing shown yet, or no more than ``k`` recalled, it
    is the ``k`` most similar. `DriverAgent` ``sticky_margin`` uses this.
    """
    if not shown or len(recalled) <= k:
        return list(recalled[:k])
    bar = recalled[k - 1].score - margin
    kept = [r for r in recalled if r.experience.id in shown and r.score >= bar][:k]
    taken = {r.experience.id for r in kept}
    fresh = [r for r in recalled if r.experience.id not in taken][: k - len(kept)]
    return sorted(kept + fresh, key=lambda r: -r.score)


def _add_llm_timings(timings: dict[str, float], completions: Sequence[Completion]) -> None:
    prompt_s = [c.prompt_seconds for c in completions if c.prompt_seconds is not None]
    if prompt_s:
        timings["llm_prompt"] = sum(prompt_s)
        timings["llm_generate"] = max(0.0, sum(c.latency_s for c in completions) - sum(prompt_s))
    if len(completions) > 1:
        timings["llm_reask"] = sum(c.latency_s for c in completions[1:])
