"""How often an adapter decides as the expert did, on a dataset's held-out questions.

`score_adapter` asks the base model with an adapter (or none) each question of a split,
greedily, as a `DriverAgent` would, and counts the answers whose decision line parses
and those that pick the expert's action. It needs no torch run, so it screens any
exported or blended adapter in minutes, before it drives a single episode. Agreement on
single scenes is not driving: a student that agrees more can still crash more (a wrong
lane change costs more than a wrong speed change), so episodes decide (docs/distill.md).
"""

from __future__ import annotations

import time
from pathlib import Path

from pydantic import BaseModel, ConfigDict

from dilu.decode import FinalLineDecoder
from dilu.distill.dataset import Split, read_samples
from dilu.errors import ConfigError
from dilu.types import GenerationSettings

__all__ = ["AdapterScore", "score_adapter"]


class AdapterScore(BaseModel):
    """What `score_adapter` counted.

    Attributes:
        model: the client's model name (base and adapter).
        split: the split asked.
        prompts: questions asked.
        parsed: answers whose decision line parses.
        expert: answers deciding as the expert did.
        actions: the decisions answered, by action name (``None``: did not parse).
        expert_actions: the expert's decisions on the same questions, by action name.
        seconds_per_answer: wall-clock time per question, prompt processing included.
    """

    model_config = ConfigDict(extra="forbid")
    model: str
    split: str
    prompts: int
    parsed: int
    expert: int
    actions: dict[str, int]
    expert_actions: dict[str, int]
    seconds_per_answer: float


def score_adapter(
    dataset: Path,
    lora: str | Path | None,
    *,
    base: str | Path = "smollm2-135m",
    split: Split = "validation",
    limit: int | None = None,
    max_tokens: int = 48,
    n_threads: int | None = None,
    flash_attn: bool = False,
) -> AdapterScore:
    """Ask ``base`` with the adapter ``lora`` a dataset split's questions and count agreement.

    Args:
        dataset: a dataset folder written by ``dilu distill dataset`` or ``merge``.
        lora: a GGUF LoRA adapter, a distilled model's name (its shipped adapter), or
            ``None`` for the base model alone.
        base: the base model (a packaged name or a GGUF path); ignored for a distilled
            model's name, which brings its own.
        split: ``validation`` (default) or ``train``.
        limit: ask only the first ``limit`` questions.
        max_tokens: the most tokens per answer (the students answer in about 31).
        n_threads: llama.cpp threads (default: all cores).
        flash_attn: llama.cpp's flash attention, as the students' eval agents ask (default:
            off, as the recorded scores were made; the decisions agree up to near-ties).

    Raises:
        ConfigError: the dataset or split is missing, or ``limit`` is below 1.
        ModelFileError: the model or adapter file is missing or damaged.
    """
    from dilu.llm.llama_cpp import LlamaCppClient
    from dilu.llm.models import DISTILLED_MODELS

    if limit is not None and limit < 1:
        raise ConfigError(f"limit must be at least 1 question, got {limit}")
    samples = read_samples(Path(dataset), split)[:limit]
    if not samples:
        raise ConfigError(
            f"{dataset} holds no {split} questions to ask; score another split or a "
            "dataset built with --validation-seeds"
        )
    if isinstance(lora, str) and lora in DISTILLED_MODELS:
        client = LlamaCppClient(
            lora, n_threads=n_threads, max_tokens=max_tokens, flash_attn=flash_attn
        )
    else:
        client = LlamaCppClient(
            base, lora=lora, n_threads=n_threads, max_tokens=max_tokens, flash_attn=flash_attn
        )
    decoder = FinalLineDecoder()
    settings = GenerationSettings(max_tokens=max_tokens, temperature=0.0)
    actions: dict[str, int] = {}
    expert_actions: dict[str, int] = {}
    parsed = agreed = 0
    start = time.perf_counter()
    try:
        for sample in samples:
            answer = client.complete(sample.messages, settings).text
            action = decoder.parse(answer, sample.available)
            parsed += action is not None
            agreed += action == sample.action
            name = action.name if action is not None else "None"
            actions[name] = actions.get(name, 0) + 1
            expert_actions[sample.action.name] = expert_actions.get(sample.action.name, 0) + 1
    finally:
        client.close()
    return AdapterScore(
        model=client.model_name,
        split=split,
        prompts=len(samples),
        parsed=parsed,
        expert=agreed,
        actions=actions,
        expert_actions=expert_actions,
        seconds_per_answer=(time.perf_counter() - start) / len(samples),
    )
