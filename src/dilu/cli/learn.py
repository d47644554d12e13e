"""``dilu learn``: learning episodes that grow a memory store, resumable from an output folder."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dilu._io import append_line, atomic_write_json
from dilu.cli.common import (
    add_fast_safe_arguments,
    add_llm_arguments,
    add_prompt_arguments,
    add_setting_arguments,
    distilled_model_warning,
    guard_spec_of,
    llm_description,
    llm_failure_limit,
    llm_spec_of,
    prompt_style_of,
    reasoning_style_of,
    setting_of,
)
from dilu.config import PROTOCOL_SEEDS
from dilu.errors import ConfigError

if TYPE_CHECKING:
    from dilu.llm.base import LLMClient
    from dilu.llm.specs import LLMSpec
    from dilu.memory.faiss_store import FaissMemoryStore
    from dilu.reflect.base import Reflector

__all__ = ["register"]


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``dilu learn``."""
    p = sub.add_parser(
        "learn",
        help="run learning episodes that add success and correction memories",
        description="Drive one episode per seed; keep key frames of clean episodes as success "
        "memories and reflect on crashes to write corrections. Rerunning with the same --out "
        "resumes: seeds already logged are skipped.",
    )
    add_setting_arguments(p)
    seeds = p.add_mutually_exclusive_group(required=True)
    seeds.add_argument("--seeds", type=int, nargs="+", help="environment seeds, one episode each")
    seeds.add_argument(
        "--seed-range",
        type=int,
        nargs=2,
        metavar=("A", "B"),
        help="seeds A, A+1, ..., B-1",
    )
    p.add_argument(
        "--allow-eval-seeds",
        action="store_true",
        help="allow learning on the protocol's evaluation seeds (which spoils them as a test)",
    )
    p.add_argument(
        "--memory",
        required=True,
        help="the store to grow (a folder); created from the five seed experiences if missing",
    )
    p.add_argument(
        "--embedder",
        default="scene",
        help="embedder of a newly created --memory: scene (default), text or hashing",
    )
    p.add_argument("--few-shot", type=int, default=3, help="experiences recalled per decision")
    p.add_argument(
        "--mode",
        choices=["live", "staged"],
        default="live",
        help="live: new memories go into --memory and are recalled from the next episode on; "
        "staged: they go into --staged-out for review and --memory is left unchanged",
    )
    p.add_argument("--staged-out", default=None, help="the staged store's folder (staged mode)")
    p.add_argument(
        "--reflector",
        choices=["teacher", "llm", "none"],
        default="llm",
        help="who writes corrections after a crash: the LLM (the paper's reflection), the "
        "rule-based teacher, or nobody",
    )
    p.add_argument(
        "--lookback",
        type=int,
        default=3,
        help="decisions up to a crash that the blame rule looks at",
    )
    p.add_argument(
        "--teacher-check",
        action="store_true",
        help="refuse LLM corrections that the teacher finds unsafe",
    )
    p.add_argument(
        "--success-every",
        type=int,
        default=5,
        help="keep every N-th frame of a clean episode as a success memory (0: none periodic)",
    )
    p.add_argument(
        "--no-success-on-change",
        action="store_true",
        help="do not also keep the frames where the decision changed",
    )
    p.add_argument(
        "--success-max",
        type=int,
        default=None,
        help="keep at most N success frames per episode, evenly spread (default: no limit)",
    )
    p.add_argument("--no-success", action="store_true", help="keep no success memories")
    add_prompt_arguments(p)
    p.add_argument(
        "--reflection-model",
        default=None,
        metavar="MODEL",
        help="reflect with another model than the one that drives, as the paper reflects with "
        "GPT-4 and drives with GPT-3.5 (--reflector llm): an embedded model name or GGUF "
        "file, or with --reflection-base-url a server's model name (default: the driver's)",
    )
    p.add_argument(
        "--reflection-base-url",
        default=None,
        help="the OpenAI-compatible server of --reflection-model; its key is read from "
        "--api-key-env",
    )
    add_fast_safe_arguments(
        p,
        fast_path=False,
        safety_help="drive behind the safety guard (strict: SafetyGuard(strict=True)) and keep "
        "each veto as a correction memory: the scene, the guard's replacement, the teacher's "
        "reasons",
    )
    p.add_argument("--max-steps", type=int, default=None, help="decisions per episode at most")
    p.add_argument(
        "--out",
        required=True,
        help="output folder: learning log (learning.jsonl), episode records, config, summary "
        "and plot; rerun with the same folder to resume",
    )
    p.add_argument("--quiet", action="store_true", help="print only each episode's result")
    add_llm_arguments(p)
    p.add_argument(
        "--llm-threads",
        type=int,
        default=None,
        help="CPU threads of the embedded model (default: all cores; 1 is far faster on a "
        "machine whose cores are busy with other work)",
    )
    p.set_defaults(func=run)


def seeds_of(args: argparse.Namespace) -> list[int]:
    """The seeds ``--seeds`` or ``--seed-range`` name, checked against the evaluation seeds.

    Raises:
        ConfigError: the range is empty, or it includes protocol seeds without
            ``--allow-eval-seeds``.
    """
    if args.seed_range is not None:
        a, b = args.seed_range
        if b <= a:
            raise ConfigError(f"--seed-range {a} {b} is empty: B must be greater than A")
        seeds = list(range(a, b))
    else:
        seeds = list(args.seeds)
    overlap = sorted(set(seeds) & set(PROTOCOL_SEEDS))
    if overlap and not args.allow_eval_seeds:
        raise ConfigError(
            f"seeds {overlap} are evaluation seeds (dilu.config.PROTOCOL_SEEDS); learning on "
            "them spoils the evaluation. Pick other seeds or pass --allow-eval-seeds"
        )
    return seeds


def open_or_create_store(path: Path, embedder: str) -> FaissMemoryStore:
    """Open the store in ``path``, or create it there from the seed experiences."""
    from dilu.memory import load_seed_experiences
    from dilu.memory.embedders.registry import make_embedder
    from dilu.memory.faiss_layout import read_manifest_if_any
    from dilu.memory.faiss_store import FaissMemoryStore

    if read_manifest_if_any(path) is not None:
        return FaissMemoryStore.open(path)
    if path.exists() and any(path.iterdir()):
        raise ConfigError(
            f"{path} exists but holds no memory store; pass an empty or new folder to --memory"
        )
    store = FaissMemoryStore(make_embedder(embedder), path)
    store.add(load_seed_experiences())
    store.save()
    print(f"created {path} with {len(store)} seed experiences")
    return store


def open_staged_store(path: Path, like: FaissMemoryStore) -> FaissMemoryStore:
    """Open the staged store in ``path``, or create an empty one with ``like``'s embedder."""
    from dilu.memory.faiss_layout import read_manifest_if_any
    from dilu.memory.faiss_store import FaissMemoryStore

    if read_manifest_if_any(path) is not None:
        return FaissMemoryStore.open(path, like.embedder)
    store = FaissMemoryStore(like.embedder, path)
    store.save()
    return store


def build_reflector(args: argparse.Namespace, llm: LLMClient) -> Reflector | None:
    """The reflector ``--reflector`` names."""
    if args.reflector == "none":
        return None
    from dilu.teacher import TeacherDriver

    if args.reflector == "teacher":
        from dilu.reflect.teacher_reflector import TeacherReflector

        teacher = TeacherDriver(reasoning=reasoning_style_of(args))
        return TeacherReflector(teacher, lookback=args.lookback)
    from dilu.reflect.llm import LLMReflector

    return LLMReflector(
        llm,
        lookback=args.lookback,
        teacher_check=TeacherDriver() if args.teacher_check else None,
    )


def reflection_spec_of(args: argparse.Namespace) -> LLMSpec | None:
    """The model ``--reflection-model`` names, or ``None`` to reflect with the driver's.

    Raises:
        ConfigError: the options do not fit together or a value is out of range.
    """
    from dilu.llm.specs import EmbeddedLLMSpec, OpenAILLMSpec

    if args.reflection_model is None:
        if args.reflection_base_url is not None:
            raise ConfigError("--reflection-base-url needs --reflection-model, the model there")
        return None
    if args.reflector != "llm":
        raise ConfigError("--reflection-model is the model of --reflector llm; drop one of them")
    try:
        if args.reflection_base_url is not None:
            return OpenAILLMSpec(
                base_url=args.reflection_base_url,
                model=args.reflection_model,
                api_key_env=args.api_key_env,
                timeout=args.timeout,
                max_retries=args.max_retries,
            )
        return EmbeddedLLMSpec(model_path=args.reflection_model, n_threads=_llm_threads(args))
    except ValueError as exc:
        raise ConfigError(f"bad reflection model option: {exc}") from None


def run(args: argparse.Namespace) -> int:
    """Run ``dilu learn``."""
    from dilu.build import build_driver, build_llm
    from dilu.envs.highway import HighwayEnvironment
    from dilu.eval.plots import plot_learning
    from dilu.learning import Learner, LearningEpisode, SuccessSampler, read_learning_log
    from dilu.memory.faiss_store import FaissMemoryStore
    from dilu.progress import Progress
    from dilu.specs import DriverSpec, MemorySpec

    if args.max_steps is not None and args.max_steps < 1:
        raise ConfigError(f"--max-steps must be at least 1, got {args.max_steps}")
    if args.success_every < 0:
        raise ConfigError(f"--success-every must be 0 or more, got {args.success_every}")
    if args.success_max is not None and args.success_max < 1:
        raise ConfigError(f"--success-max must be at least 1, got {args.success_max}")
    if args.success_every == 0 and args.no_success_on_change and not args.no_success:
        raise ConfigError(
            "--success-every 0 with --no-success-on-change selects no frame; "
            "use --no-success to keep no success memories"
        )
    if args.mode == "staged" and not args.staged_out:
        raise ConfigError("--mode staged needs --staged-out DIR, the folder to stage memories in")
    if args.mode == "live" and args.staged_out:
        raise ConfigError("--staged-out is only used with --mode staged")
    seeds = seeds_of(args)
    setting = setting_of(args)
    failure_limit = llm_failure_limit(args)
    out = Path(args.out)
    stores = {
        "memory": str(Path(args.memory).resolve()),
        "staged_out": str(Path(args.staged_out).resolve()) if args.staged_out else None,
    }
    _check_same_stores(out, stores)
    sampler = None
    if not args.no_success:
        sampler = SuccessSampler(
            every=args.success_every or None,
            on_change=not args.no_success_on_change,
            max_per_episode=args.success_max,
        )

    spec = DriverSpec(
        llm=llm_spec_of(args, n_threads=_llm_threads(args)),
        # Resolved, so a folder named like the seed memory is still that folder.
        memory=MemorySpec(source=str(Path(args.memory).resolve()), mode="open"),
        few_shot=args.few_shot,
        prompt=prompt_style_of(args),
        safety=guard_spec_of(args),
        max_llm_failures=failure_limit,
    )
    reflection_spec = reflection_spec_of(args)
    # The clients check their options and model files when built (the model loads on its
    # first request), so a wrong model path fails here, before the store is created.
    reflection_llm = build_llm(reflection_spec) if reflection_spec is not None else None
    build_llm(spec.llm).close()
    open_or_create_store(Path(args.memory), args.embedder).close()
    warning = distilled_model_warning(spec.llm, spec.prompt, spec.few_shot)
    if warning is not None:
        print(f"warning: {warning}", file=sys.stderr)
    agent = build_driver(spec)
    llm, memory = agent.llm, agent.memory
    # build_driver opened the store itself: a FaissMemoryStore.
    assert isinstance(memory, FaissMemoryStore)
    staged = open_staged_store(Path(args.staged_out), memory) if args.mode == "staged" else None
    learner = Learner(
        staged if staged is not None else memory,
        build_reflector(args, reflection_llm or llm),
        sampler=sampler,
        mode=args.mode,
    )
    config: dict[str, Any] = {
        "command": "learn",
        "setting": setting.model_dump(mode="json"),
        "seeds": seeds,
        "max_steps": args.max_steps,
        "mode": args.mode,
        **stores,
        "memory_size_at_start": len(memory),
        "few_shot": args.few_shot,
        "description": args.description,
        "shot_order": args.shot_order,
        "lessons": args.lessons,
        "reflector": args.reflector,
        "reflection_llm": llm_description(reflection_spec) if reflection_spec else None,
        "lookback": args.lookback,
        "teacher_check": args.teacher_check,
        "safety": args.safety,
        "success": sampler.model_dump() if sampler is not None else None,
        "agent": agent.name,
        "llm": {**llm_description(spec.llm), "threads": args.llm_threads},
        "max_llm_failures": failure_limit,
    }
    out.mkdir(parents=True, exist_ok=True)
    if (out / "config.json").exists():
        # A resumed run keeps the first start's configuration and logs each restart's.
        append_line(out / "restarts.jsonl", json.dumps(config))
    else:
        atomic_write_json(out / "config.json", config)

    limit = args.max_steps or setting.decisions
    logged = {e.seed for e in read_learning_log(out)} & set(seeds)
    bar = Progress(len(seeds), label="episodes", done=len(logged))

    def on_episode(entry: LearningEpisode) -> None:
        kinds = (
            ", ".join(
                f"{a.kind.value}@{a.frame}" + (" (replaced same key)" if a.replaced else "")
                for a in entry.added
            )
            or "nothing"
        )
        bar.advance()
        bar.print(
            f"seed {entry.seed}: {entry.outcome.value}, success steps "
            f"{entry.success_steps}/{limit}; added {kinds}; rejected {len(entry.rejected)}; "
            f"memory {entry.memory_size}"
        )

    def on_step(record: Any) -> None:
        if not args.quiet:
            d = record.decision
            bar.print(
                f"  step {record.step + 1:>2}/{limit} {d.action.name:<10} ({d.status.value}) "
                f"{d.latency_s:5.2f} s{'  CRASH' if record.crashed else ''}"
            )

    env = HighwayEnvironment(setting)
    try:
        report = learner.run(
            agent,
            env,
            seeds,
            out_dir=out,
            max_steps=args.max_steps,
            on_episode=on_episode,
            on_step=on_step,
        )
    finally:
        bar.close()
        env.close()
        llm.close()
        if reflection_llm is not None:
            reflection_llm.close()
        memory.close()
        if staged is not None:
            staged.close()
    if report.resumed:
        print(f"resumed: {len(report.resumed)} seeds were already logged in {out}")
    steps = [e.success_steps for e in report.episodes]
    summary = {
        "episodes": len(report.episodes),
        "completed": sum(e.outcome.value == "completed" for e in report.episodes),
        "success_steps": steps,
        "added_by_kind": report.added_by_kind(),
        "replaced_by_kind": report.replaced_by_kind(),
        "rejected_by_reason": report.rejected_by_reason(),
        "memory_size": report.episodes[-1].memory_size if report.episodes else len(memory),
    }
    atomic_write_json(out / "summary.json", summary)
    if report.episodes:
        try:
            plot = plot_learning(report.episodes, out / "learning.png")
            print(f"plot: {plot}")
        except ImportError as exc:
            print(f"no plot: {exc}", file=sys.stderr)
    print(
        f"{summary['episodes']} episodes, {summary['completed']} completed; added "
        f"{summary['added_by_kind'] or 'nothing'}; memory {summary['memory_size']}; "
        f"log {out / 'learning.jsonl'}"
    )
    return 1 if any(e.outcome.value == "error" for e in report.episodes) else 0


def _llm_threads(args: argparse.Namespace) -> int | None:
    """``--llm-threads``, checked: at least 1, and for the embedded model only."""
    if args.llm_threads is None:
        return None
    if args.llm_threads < 1:
        raise ConfigError(f"--llm-threads must be at least 1, got {args.llm_threads}")
    if args.llm != "embedded":
        raise ConfigError(
            "--llm-threads sets the embedded model's threads; drop it with --llm openai"
        )
    return int(args.llm_threads)


def _check_same_stores(out: Path, stores: dict[str, str | None]) -> None:
    """Refuse to resume a run folder with other stores than it began with."""
    previous_path = out / "config.json"
    if not previous_path.exists():
        return
    previous = json.loads(previous_path.read_text(encoding="utf-8"))
    for name, path in stores.items():
        if previous.get(name) != path:
            raise ConfigError(
                f"{out} is a learning run with {name.replace('_', '-')} {previous.get(name)}; "
                f"this one has {path}. Resume with the same stores or use another --out"
            )


if __name__ == "__main__":  # pragma: no cover
    from dilu.cli import main

    sys.exit(main(["learn", *sys.argv[1:]]))
