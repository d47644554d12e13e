"""Plug your own model into dilu by subclassing `LLMClient`.

This client wraps any Python callable that maps a prompt string to text: a local
pipeline, a call into another SDK, a rule system. Here the callable is a toy that
always keeps the lane, so the example runs anywhere; replace `keep_lane` with yours.

Run: python examples/custom_llm_client.py
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from dilu import (
    Completion,
    DriverAgent,
    GenerationSettings,
    HighwayEnvironment,
    LLMClient,
    Message,
)


class CallableClient(LLMClient):
    """An `LLMClient` over a plain ``prompt -> text`` function."""

    def __init__(self, generate: Callable[[str], str], name: str = "my-model") -> None:
        self._generate = generate
        self._name = name

    @property
    def model_name(self) -> str:
        return self._name

    def complete(
        self, messages: Sequence[Message], settings: GenerationSettings | None = None
    ) -> Completion:
        prompt = "\n\n".join(f"[{m.role}]\n{m.content}" for m in messages)
        if settings is not None and settings.choices:
            # A re-ask: the answer must be exactly one of these action ids.
            prompt += "\nAnswer with one of: " + ", ".join(settings.choices)
        started = time.perf_counter()
        text = self._generate(prompt)
        return Completion(
            text=text,
            model=self._name,
            prompt_tokens=len(prompt.split()),
            completion_tokens=len(text.split()),
            latency_s=time.perf_counter() - started,
        )


def keep_lane(prompt: str) -> str:
    return "Nothing forces a change, so I hold my lane and speed.\nFinal decision: 1"


if __name__ == "__main__":
    agent = DriverAgent(CallableClient(keep_lane), few_shot=0)
    with HighwayEnvironment("lane-4-density-2") as env:
        result = agent.run_episode(env, seed=5838, max_steps=5)
    print(f"{agent.name}: {result.success_steps} steps, {result.outcome.value}")
    print(result.steps[0].decision.prompt[-1].content)
