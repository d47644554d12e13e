"""Arguments shared by the sub-commands, and their parsing into specs: which LLM, memory, setting.

The commands build nothing themselves: they parse flags into the specs `dilu.build`
turns into objects, the same specs an evaluation config becomes.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from dilu.config import DEFAULT_INTENTION, SETTINGS, HighwaySetting, resolve_setting
from dilu.errors import ConfigError
from dilu.llm.models import DEFAULT_MODEL, DISTILLED_MODELS, PACKAGED_MODELS

if TYPE_CHECKING:
    from dilu.fast_path import FastPath
    from dilu.llm.specs import LLMSpec
    from dilu.prompt import PromptStyle
    from dilu.specs import GuardSpec, MemorySpec
    from dilu.teacher import ReasoningStyle

__all__ = [
    "add_fast_safe_arguments",
    "add_llm_arguments",
    "add_memory_arguments",
    "add_prompt_arguments",
    "add_setting_arguments",
    "fast_path_of",
    "guard_spec_of",
    "llm_description",
    "llm_failure_limit",
    "llm_spec_of",
    "memory_spec_of",
    "prompt_style_of",
    "reasoning_style_of",
    "setting_of",
]


def add_setting_arguments(parser: argparse.ArgumentParser) -> None:
    """``--setting`` and ``--env-id``."""
    parser.add_argument(
        "--setting",
        default="lane-4-density-2",
        help=f"environment setting: one of {', '.join(SETTINGS)} or any lane-L-density-D",
    )
    parser.add_argument(
        "--env-id",
        choices=["highway-v0", "highway-fast-v0"],
        default=None,
        help="highway-env id (default: the setting's, highway-v0 as in the protocol)",
    )


def setting_of(args: argparse.Namespace) -> HighwaySetting:
    """The setting ``--setting`` and ``--env-id`` name."""
    setting = resolve_setting(args.setting)
    if args.env_id:
        setting = setting.with_env(args.env_id)
    return setting


def add_llm_arguments(parser: argparse.ArgumentParser) -> None:
    """Options choosing and configuring the LLM backend."""
    g = parser.add_argument_group("LLM")
    g.add_argument(
        "--llm",
        choices=["embedded", "openai"],
        default="embedded",
        help="embedded: the in-process llama.cpp model (default, offline); "
        "openai: any OpenAI-compatible server (OpenAI, vLLM, Ollama, llama.cpp server)",
    )
    g.add_argument(
        "--base-url",
        default="http://127.0.0.1:8000/v1",
        help="server URL (openai; default: http://127.0.0.1:8000/v1, a server on this machine)",
    )
    g.add_argument(
        "--model",
        default=None,
        help="model name on the server (openai); for the embedded model, the same as "
        "--model-path (a packaged or distilled model name, or a GGUF file)",
    )
    g.add_argument(
        "--api-key-env",
        default="OPENAI_API_KEY",
        help="environment variable holding the API key (openai); the key is never written",
    )
    g.add_argument(
        "--model-path",
        default=None,
        help="the embedded model: a GGUF file, a packaged model name "
        f"({DEFAULT_MODEL}, the default; "
        f"{', '.join(n for n in PACKAGED_MODELS if n != DEFAULT_MODEL)}) or a distilled one "
        f"({', '.join(DISTILLED_MODELS) or 'none shipped'}: base model and adapter; ask it "
        "with --description brief --few-shot 0, as it was trained)",
    )
    g.add_argument(
        "--lora",
        default=None,
        metavar="ADAPTER",
        help="a GGUF LoRA adapter applied to the embedded model (dilu distill export writes one)",
    )
    g.add_argument(
        "--flash-attn",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="llama.cpp's flash attention for the embedded model (default: on; the same "
        "decisions up to floating-point near-ties and about 10 %% faster prompt processing, "
        "docs/results.md; --no-flash-attn as before)",
    )
    g.add_argument("--temperature", type=float, default=0.0)
    g.add_argument("--max-tokens", type=int, default=None, help="most tokens per answer")
    g.add_argument("--timeout", type=float, default=60.0, help="seconds per request (openai)")
    g.add_argument(
        "--max-retries", type=int, default=3, help="retries on timeouts, 429 and 5xx (openai)"
    )
    g.add_argument(
        "--choice-mode",
        choices=["none", "grammar", "guided_choice"],
        default="none",
        help="how a re-ask constrains the answer to the action ids (openai): a llama.cpp "
        "grammar, vLLM's guided_choice, or only the prompt's instruction",
    )
    g.add_argument(
        "--max-llm-failures",
        type=int,
        default=3,
        metavar="N",
        help="stop the run once N decisions in a row fail with the same kind of LLM error "
        "(a refused API key stops at once); 0 never stops and drives on the fallback "
        "action (default: 3)",
    )


def llm_failure_limit(args: argparse.Namespace) -> int | None:
    """``--max-llm-failures`` as `DriverAgent` takes it: ``None`` for 0 (never stop).

    Raises:
        ConfigError: the value is negative.
    """
    if args.max_llm_failures < 0:
        raise ConfigError(
            f"--max-llm-failures must be 0 (never stop) or more, got {args.max_llm_failures}"
        )
    return args.max_llm_failures or None


def llm_spec_of(args: argparse.Namespace, *, n_threads: int | None = None) -> LLMSpec:
    """The LLM spec the LLM options describe.

    Args:
        args: the parsed options.
        n_threads: the embedded model's CPU threads (``dilu learn --llm-threads``).

    Raises:
        ConfigError: ``--llm openai`` has no ``--model``, or a value is out of range.
    """
    from dilu.llm.specs import EmbeddedLLMSpec, OpenAILLMSpec

    if args.llm == "openai" and args.lora is not None:
        raise ConfigError("--lora applies to the embedded model; an OpenAI server loads its own")
    if args.llm == "openai" and not args.model:
        raise ConfigError("--llm openai needs --model NAME (the model name on the server)")
    try:
        if args.llm == "openai":
            return OpenAILLMSpec(
                base_url=args.base_url,
                model=args.model,
                api_key_env=args.api_key_env,
                temperature=args.temperature,
                max_tokens=args.max_tokens,
                timeout=args.timeout,
                max_retries=args.max_retries,
                choice_mode=args.choice_mode,
            )
        if args.model is not None and args.model_path is not None:
            raise ConfigError("give the embedded model once: --model or --model-path, not both")
        return EmbeddedLLMSpec(
            model_path=args.model_path or args.model,
            lora=args.lora,
            temperature=args.temperature,
            max_tokens=args.max_tokens,
            n_threads=n_threads,
            flash_attn=args.flash_attn,
        )
    except ValidationError as exc:
        raise ConfigError(f"bad LLM option: {_problems(exc)}") from None


def distilled_model_warning(spec: LLMSpec, style: PromptStyle, few_shot: int) -> str | None:
    """A warning when a distilled model is asked otherwise than it was trained, else ``None``."""
    from dilu.llm.specs import EmbeddedLLMSpec

    if not isinstance(spec, EmbeddedLLMSpec) or spec.model_path is None:
        return None
    model = DISTILLED_MODELS.get(spec.model_path)
    return model.mismatch(style.description, few_shot) if model is not None else None


def _problems(exc: ValidationError) -> str:
    """A validation error in one line: each field, what is wrong, what was given."""
    lines = []
    for e in exc.errors():
        field = ".".join(str(part) for part in e["loc"])
        if e["type"] == "value_error":  # our own validators: the message says it all
            lines.append(str(e["msg"]).removeprefix("Value error, "))
        else:
            lines.append(f"{field}: {e['msg'][:1].lower()}{e['msg'][1:]}, got {e['input']!r}")
    return "; ".join(lines)


def llm_description(spec: LLMSpec) -> dict[str, Any]:
    """The LLM as recorded in a run's configuration: never the key itself."""
    if spec.kind == "openai":
        return {
            "backend": "openai",
            "base_url": spec.base_url,
            "model": spec.model,
            "api_key_env": spec.api_key_env,
            "api_key_set": bool(os.environ.get(spec.api_key_env or "")),
            "temperature": spec.temperature,
            "max_tokens": spec.max_tokens,
            "timeout": spec.timeout,
            "max_retries": spec.max_retries,
            "choice_mode": spec.choice_mode,
        }
    if spec.kind == "embedded":
        return {
            "backend": "embedded",
            "model_path": spec.model_path,
            "lora": spec.lora,
            "temperature": spec.temperature,
            "max_tokens": spec.max_tokens,
        }
    return {"backend": spec.kind, **spec.model_dump(exclude={"kind"})}


def add_prompt_arguments(parser: argparse.ArgumentParser) -> None:
    """How questions read: the description style, its facts, the intention, the examples' layout."""
    g = parser.add_argument_group("prompt")
    g.add_argument(
        "--description",
        dest="description",
        choices=["full", "compact", "brief"],
        default="full",
        help="how scenes are described: full sentences (default), compact lines, or brief "
        "relative numbers with times to collision, the prompt distilled models are trained "
        "on (docs/distill.md)",
    )
    g.add_argument(
        "--compact",
        dest="description",
        action="store_const",
        const="compact",
        help="the same as --description compact: fewer prompt tokens, faster decisions "
        "(docs/embedded-llm.md)",
    )
    g.add_argument(
        "--risk-facts",
        action="store_true",
        help="add gaps, closing speeds and time to collision to the description",
    )
    g.add_argument("--intention", default=DEFAULT_INTENTION, help="the driving intention")
    g.add_argument(
        "--shot-order",
        choices=["stable", "reuse", "similarity"],
        default="stable",
        help="how recalled examples are laid out: stable (oldest first, the default: more of "
        "each prompt repeats the last one's), reuse, or similarity (the most similar right "
        "before the question)",
    )
    g.add_argument(
        "--no-lessons",
        dest="lessons",
        action="store_false",
        help="show a recalled correction's reasoning without its lesson",
    )


def prompt_style_of(args: argparse.Namespace) -> PromptStyle:
    """The prompt style the ``add_prompt_arguments`` options name."""
    from dilu.prompt import PromptStyle

    return PromptStyle(
        description=args.description,
        risk_facts=args.risk_facts,
        intention=args.intention,
        shot_order=args.shot_order,
        lessons=args.lessons,
    )


def add_memory_arguments(parser: argparse.ArgumentParser) -> None:
    """``--memory`` and ``--few-shot``."""
    g = parser.add_argument_group("memory")
    g.add_argument(
        "--memory",
        default="seed",
        help="experience store directory, 'seed' for the five shipped seed experiences "
        "(default), or 'none' to drive zero-shot",
    )
    g.add_argument("--few-shot", type=int, default=3, help="experiences recalled per decision")


def memory_spec_of(args: argparse.Namespace) -> MemorySpec | None:
    """The memory ``--memory`` and ``--few-shot`` name (the store itself), ``None`` for zero-shot.

    Raises:
        ConfigError: the memory folder does not exist.
    """
    from dilu.specs import SEED_MEMORY, MemorySpec

    if args.memory == "none" or args.few_shot == 0:
        return None
    path = Path(args.memory)
    if args.memory != SEED_MEMORY and not path.exists():
        raise ConfigError(
            f"memory directory {path} does not exist; create one with 'dilu memory init {path}' "
            "or pass --memory seed"
        )
    return MemorySpec(source=args.memory, mode="open")


def add_fast_safe_arguments(
    parser: argparse.ArgumentParser, *, safety_help: str, fast_path: bool = True
) -> None:
    """``--safety`` (and, with ``fast_path``, ``--fast-path`` and its rule)."""
    g = parser.add_argument_group("fast path and safety guard (docs/fast-safe.md)")
    if fast_path:
        g.add_argument(
            "--fast-path",
            action="store_true",
            help="act on close, agreeing recalled experiences without asking the LLM "
            "(FastPath: the 2 most similar at similarity >= 0.97 by default)",
        )
        g.add_argument(
            "--fast-path-score",
            type=float,
            default=None,
            metavar="S",
            help="the fast path's lowest similarity that counts as familiar (implies --fast-path)",
        )
        g.add_argument(
            "--fast-path-agree",
            type=int,
            default=None,
            metavar="N",
            help="how many of the most similar experiences must qualify and agree (implies "
            "--fast-path)",
        )
    g.add_argument(
        "--safety",
        nargs="?",
        const="plain",
        choices=["plain", "strict"],
        default=None,
        help=safety_help,
    )


def fast_path_of(args: argparse.Namespace) -> FastPath | None:
    """The `FastPath` rule the fast-path options ask for, or ``None``.

    Raises:
        ConfigError: the rule's values are out of range.
    """
    score, agree = args.fast_path_score, args.fast_path_agree
    if not (args.fast_path or score is not None or agree is not None):
        return None
    from dilu.fast_path import FastPath

    rule = {k: v for k, v in (("min_score", score), ("min_agree", agree)) if v is not None}
    try:
        return FastPath(**rule)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'--fast-path-score' if e['loc'][0] == 'min_score' else '--fast-path-agree'} "
            f"{e['msg'].lower()}"
            for e in exc.errors()
        )
        raise ConfigError(f"bad fast-path rule: {problems}") from None


def reasoning_style_of(args: argparse.Namespace) -> ReasoningStyle:
    """The teacher's reasoning style for the run's description (its own name but for full)."""
    styles: dict[str, ReasoningStyle] = {"compact": "compact", "brief": "brief"}
    return styles.get(args.description, "full")


def guard_spec_of(args: argparse.Namespace) -> GuardSpec | None:
    """The safety guard ``--safety`` asks for, its reasons in the run's reasoning style."""
    if args.safety is None:
        return None
    from dilu.specs import GuardSpec

    return GuardSpec(strict=args.safety == "strict", reasoning=reasoning_style_of(args))
