"""Running one episode of any `Policy` in any `Environment`, recording every step."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from dilu.envs.base import Environment
from dilu.errors import LLMUnavailableError
from dilu.policy import Policy
from dilu.types import EpisodeOutcome, EpisodeResult, StepRecord

__all__ = ["StepCallback", "run_episode"]

logger = logging.getLogger(__name__)

StepCallback = Callable[[StepRecord], None]


def run_episode(
    policy: Policy,
    env: Environment,
    seed: int | None = None,
    *,
    max_steps: int | None = None,
    on_step: StepCallback | None = None,
    frames: list[np.ndarray] | None = None,
) -> EpisodeResult:
    """Drive ``policy`` through one episode of ``env`` and record it.

    The episode ends at a collision, at the environment's end, or after
    ``max_steps`` decisions. An exception from the policy or the environment ends
    the episode with outcome ``ERROR`` and the message in ``error``; it is never
    counted as a success. `LLMUnavailableError` is the exception: the LLM keeps
    failing, every later episode would fail the same way, so it propagates and the
    caller's run stops.

    Args:
        policy: the driver.
        env: the environment; it is reset with ``seed``.
        seed: the environment seed.
        max_steps: stop after this many decisions (default: the environment's length).
        on_step: called with each step record as soon as it exists (progress, logging).
        frames: when given, a frame is appended after reset and after every step.

    Returns:
        The episode record; ``success_steps`` counts decisions completed without collision.

    Raises:
        LLMUnavailableError: the policy's LLM failed too many decisions in a row.
    """
    started = time.perf_counter()
    result = EpisodeResult(seed=seed, setting=env.setting_name, outcome=EpisodeOutcome.STOPPED)
    limit = max_steps if max_steps is not None else env.max_decisions
    try:
        policy.reset()
        scene = env.reset(seed)
        if frames is not None:
            frames.append(env.render())
        step = 0
        while limit is None or step < limit:
            decision = policy.decide(scene)
            t0 = time.perf_counter()
            outcome = env.step(decision.action)
            record = StepRecord(
                step=step,
                scene=scene,
                decision=decision,
                reward=outcome.reward,
                crashed=outcome.crashed,
                env_seconds=time.perf_counter() - t0,
            )
            result.steps.append(record)
            if frames is not None:
                frames.append(env.render())
            if on_step is not None:
                on_step(record)
            step += 1
            if outcome.crashed:
                result.crashed = True
                result.outcome = EpisodeOutcome.COLLISION
                break
            result.success_steps = step
            if outcome.done:
                result.outcome = EpisodeOutcome.COMPLETED
                break
            scene = outcome.scene
        else:
            if limit is not None and env.max_decisions is not None and limit >= env.max_decisions:
                result.outcome = EpisodeOutcome.COMPLETED
    except LLMUnavailableError:
        raise
    except Exception as exc:  # noqa: BLE001 - any failure is recorded, never a success
        logger.exception("episode seed=%s failed", seed)
        result.outcome = EpisodeOutcome.ERROR
        result.error = f"{type(exc).__name__}: {exc}"
    result.wall_seconds = time.perf_counter() - started
    return result
