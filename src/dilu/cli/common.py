"""Arguments and builders shared by the sub-commands: which LLM, which memory, which setting."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from dilu.config import SETTINGS, HighwaySetting, resolve_setting
from dilu.errors import ConfigError
from dilu.llm.base import LLMClient
from dilu.llm.models import DEFAULT_MODEL, PACKAGED_MODELS
from dilu.memory.base import MemoryStore

__all__ = [
    "add_fast_safe_arguments",
    "add_llm_arguments",
    "add_memory_arguments",
    "add_setting_arguments",
    "build_fast_path",
    "build_guard",
    "build_llm",
    "build_memory",
    "build_setting",
    "llm_description",
    "llm_failure_limit",
    "styled_teacher",
    "write_json",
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


def build_setting(args: argparse.Namespace) -> HighwaySetting:
    """The setting the arguments name."""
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
    g.add_argument("--model", default=None, help="model name on the server (openai)")
    g.add_argument(
        "--api-key-env",
        default="OPENAI_API_KEY",
        help="environment variable holding the API key (openai); the key is never written",
    )
    g.add_argument(
        "--model-path",
        default=None,
        help="the embedded model: a GGUF file or a packaged model name "
        f"({DEFAULT_MODEL}, the default; "
        f"{', '.join(n for n in PACKAGED_MODELS if n != DEFAULT_MODEL)})",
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


def build_llm(args: argparse.Namespace) -> LLMClient:
    """The LLM client the arguments describe."""
    if args.llm == "openai":
        from dilu.llm.openai_compat import OpenAICompatibleClient

        if not args.model:
            raise ConfigError("--llm openai needs --model NAME (the model name on the server)")
        kwargs: dict[str, Any] = {
            "api_key_env": args.api_key_env,
            "temperature": args.temperature,
            "timeout": args.timeout,
            "max_retries": args.max_retries,
            "choice_mode": args.choice_mode,
        }
        if args.max_tokens is not None:
            kwargs["max_tokens"] = args.max_tokens
        return OpenAICompatibleClient(args.base_url, args.model, **kwargs)
    from dilu.llm.llama_cpp import LlamaCppClient

    kwargs = {"temperature": args.temperature}
    if args.max_tokens is not None:
        kwargs["max_tokens"] = args.max_tokens
    return LlamaCppClient(args.model_path, **kwargs)


def llm_description(args: argparse.Namespace) -> dict[str, Any]:
    """The LLM options as recorded in a run's configuration: never the key itself."""
    if args.llm == "openai":
        return {
            "backend": "openai",
            "base_url": args.base_url,
            "model": args.model,
            "api_key_env": args.api_key_env,
            "api_key_set": bool(os.environ.get(args.api_key_env or "")),
            "temperature": args.temperature,
            "max_tokens": args.max_tokens,
            "timeout": args.timeout,
            "max_retries": args.max_retries,
            "choice_mode": args.choice_mode,
        }
    return {
        "backend": "embedded",
        "model_path": args.model_path,
        "temperature": args.temperature,
        "max_tokens": args.max_tokens,
    }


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


def build_memory(args: argparse.Namespace) -> MemoryStore | None:
    """The memory store the arguments name, or ``None`` for zero-shot."""
    if args.memory == "none" or args.few_shot == 0:
        return None
    from dilu.memory import FaissMemoryStore, load_seed_experiences

    if args.memory == "seed":
        store = FaissMemoryStore()
        store.add(load_seed_experiences())
        return store
    path = Path(args.memory)
    if not path.exists():
        raise ConfigError(
            f"memory directory {path} does not exist; create one with 'dilu memory init {path}' "
            "or pass --memory seed"
        )
    return FaissMemoryStore.open(path)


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


def build_fast_path(args: argparse.Namespace) -> Any:
    """The `FastPath` the arguments ask for, or ``None``.

    Raises:
        ConfigError: the rule's values are out of range.
    """
    score, agree = args.fast_path_score, args.fast_path_agree
    if not (args.fast_path or score is not None or agree is not None):
        return None
    from pydantic import ValidationError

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


def styled_teacher(args: argparse.Namespace) -> Any:
    """A `TeacherDriver` that writes in the run's reasoning style (compact with --compact)."""
    from dilu.teacher import ReasoningStyle, TeacherDriver

    style: ReasoningStyle = "compact" if args.description == "compact" else "full"
    return TeacherDriver(reasoning=style)


def build_guard(args: argparse.Namespace) -> Any:
    """The safety guard ``--safety`` asks for, its reasons in the run's reasoning style."""
    if args.safety is None:
        return None
    from dilu.safety import SafetyGuard

    return SafetyGuard(styled_teacher(args), strict=args.safety == "strict")


def write_json(path: Path, data: Any) -> None:
    """Write ``data`` as indented JSON, atomically (write aside, then rename)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2, default=str)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
