"""Drive with your own model: subclass `LLMClient` and hand it to `DriverAgent`.

`ChatFunctionClient` wraps any function that takes OpenAI-style chat messages and a
token limit and returns the answer text: a transformers pipeline, another vendor's
SDK, a rule system. The stand-in used here, `cautious_rules`, reads the scenario
text and answers in the format the agent expects, so the example runs anywhere
without a model; pass your own function instead.

Run: python examples/custom_llm_client.py [--max-steps N]
"""

from __future__ import annotations

import argparse
import re
import time
from collections.abc import Callable, Sequence

from dilu import (
    Completion,
    DriverAgent,
    GenerationSettings,
    HighwayEnvironment,
    LLMClient,
    LLMError,
    Message,
)
from dilu.errors import LLMTimeoutError
from dilu.testing import check_llm_client

ChatFunction = Callable[[list[dict[str, str]], int], str]
"""``chat(messages, max_tokens) -> text``, with messages as ``{"role": ..., "content": ...}``."""


class ChatFunctionClient(LLMClient):
    """An `LLMClient` over a plain chat function.

    Token counts are words, which is close enough for budgets and reports; use your
    tokenizer instead if you have one.
    """

    def __init__(self, chat: ChatFunction, name: str, max_tokens: int = 256) -> None:
        self._chat = chat
        self._name = name
        self._max_tokens = max_tokens

    @property
    def model_name(self) -> str:
        return self._name

    def complete(
        self, messages: Sequence[Message], settings: GenerationSettings | None = None
    ) -> Completion:
        settings = settings or GenerationSettings()
        max_tokens = settings.max_tokens or self._max_tokens
        # settings.choices, on a re-ask, lists the only valid whole answers (action ids).
        # A backend that can constrain decoding should enforce it; a plain function cannot,
        # and the re-ask's own message already asks for one of them.
        payload = [{"role": m.role, "content": m.content} for m in messages]
        started = time.perf_counter()
        try:
            text = self._chat(payload, max_tokens)
        except TimeoutError as exc:
            raise LLMTimeoutError(f"{self._name} did not answer in time: {exc}") from exc
        except Exception as exc:
            # Any failure becomes an LLMError: the agent then records it and falls back to
            # a safe action instead of stopping the episode.
            raise LLMError(f"{self._name} failed: {type(exc).__name__}: {exc}") from exc
        return Completion(
            text=text,
            model=self._name,
            prompt_tokens=sum(len(m["content"].split()) for m in payload),
            completion_tokens=len(text.split()),
            latency_s=time.perf_counter() - started,
            finish_reason="stop",
        )


_EGO_SPEED = re.compile(r"Your speed is ([\d.]+) m/s")
_AHEAD = re.compile(r"in your lane, ([\d.]+) m ahead: speed ([\d.]+) m/s")
_ACTION = re.compile(r"^([0-4]) ([A-Z_]+):", re.MULTILINE)


def cautious_rules(messages: list[dict[str, str]], max_tokens: int) -> str:
    """A stand-in for a model: slow down when the car ahead is close, else speed up or keep."""
    question = next(m["content"] for m in reversed(messages) if m["role"] == "user")
    available = {name: int(i) for i, name in _ACTION.findall(question)}
    ego = _EGO_SPEED.search(question)
    ahead = _AHEAD.search(question)
    speed = float(ego.group(1)) if ego else 0.0
    if ahead is None:
        reason, wanted = "My lane is clear ahead, so I can speed up.", "FASTER"
    else:
        gap, their_speed = float(ahead.group(1)), float(ahead.group(2))
        headway = gap / max(speed, 0.1)
        if headway < 2.0 and speed >= their_speed:
            reason = f"The car ahead is {gap:.0f} m away ({headway:.1f} s) and not faster than me."
            wanted = "SLOWER"
        elif headway > 4.0:
            reason, wanted = f"The car ahead is {gap:.0f} m away, a safe gap.", "FASTER"
        else:
            reason, wanted = f"The car ahead is {gap:.0f} m away; I keep my speed.", "IDLE"
    action = available.get(wanted, available.get("IDLE", 1))
    answer = f"{reason}\nFinal decision: {action}"
    words = answer.split()
    return answer if len(words) <= max_tokens else " ".join(words[:max_tokens])


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Drive an episode with a custom LLM client.")
    parser.add_argument("--max-steps", type=int, default=10, help="decisions at most")
    args = parser.parse_args()

    client = ChatFunctionClient(cautious_rules, name="cautious-rules")
    check_llm_client(client)  # the contract the built-in clients pass

    agent = DriverAgent(client, few_shot=0)  # no memory: zero-shot
    with HighwayEnvironment("lane-4-density-2") as env:
        result = agent.run_episode(env, seed=5838, max_steps=args.max_steps)

    print("The question of the first decision:\n" + result.steps[0].decision.prompt[-1].content)
    print("\nDecisions:")
    for step in result.steps:
        first_line = step.decision.raw_text.splitlines()[0] if step.decision.raw_text else ""
        print(f"  {step.step:2d} {step.decision.action.name:<10} {first_line}")
    print(f"{agent.name}: {result.success_steps} steps, {result.outcome.value}")
