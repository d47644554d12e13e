"""``dilu distill``: build a distillation dataset, fine-tune a small model on it, export it."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from dilu.errors import ConfigError

if TYPE_CHECKING:
    from dilu.distill.dataset import DatasetReport

__all__ = ["register"]


def _seed_range(text: str) -> list[int]:
    """``A-B`` (both included) or ``A,B,C``."""
    try:
        if "-" in text:
            a, b = (int(x) for x in text.split("-", 1))
            if b < a:
                raise ValueError
            return list(range(a, b + 1))
        return [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a seed list: use A-B (both included) or A,B,C"
        ) from None


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``dilu distill`` and its sub-commands."""
    p = sub.add_parser(
        "distill",
        help="train a small model to drive (System I): dataset, training, export",
        description="Distil an expert into a small model. See docs/distill.md.",
    )
    actions = p.add_subparsers(dest="distill_command", metavar="ACTION", required=True)

    ds = actions.add_parser(
        "dataset",
        help="write chat samples: the agent's questions, answered by an expert or a memory",
    )
    ds.add_argument("out", type=Path, help="the dataset folder to write")
    ds.add_argument(
        "--seeds", type=_seed_range, default=None, help="expert episodes, e.g. 10000-10199"
    )
    ds.add_argument(
        "--validation-seeds",
        type=_seed_range,
        default=[],
        help="expert episodes held out for validation, e.g. 10900-10919",
    )
    ds.add_argument(
        "--expert",
        choices=["teacher", "lookahead"],
        default="teacher",
        help="teacher: the rule-based driver; lookahead: tries each action in copies of "
        "the simulator (privileged, offline only)",
    )
    ds.add_argument("--horizon", type=int, default=4, help="lookahead decisions (default 4)")
    ds.add_argument(
        "--memory",
        type=Path,
        action="append",
        default=[],
        help="a memory store whose experiences become samples too (repeatable)",
    )
    ds.add_argument("--setting", action="append", default=None, help="setting(s) to drive")
    ds.add_argument("--few-shot", type=int, default=0, help="examples in each prompt (default 0)")
    ds.add_argument(
        "--description",
        choices=["full", "compact", "brief"],
        default="brief",
        help="question style (default brief)",
    )
    ds.add_argument(
        "--answer",
        choices=["full", "compact", "brief"],
        default="brief",
        help="the teacher's reasoning style for answers (default brief)",
    )
    ds.add_argument(
        "--explore",
        type=float,
        default=0.1,
        help="chance per decision that the car takes a random action (default 0.1)",
    )
    ds.add_argument(
        "--contrast",
        type=float,
        default=0.0,
        metavar="P",
        help="chance per scene of also writing its contrast: the scene with one vehicle of "
        "a lane-change target moved just far enough that the teacher decides otherwise "
        "(default 0: none; teacher expert only)",
    )
    ds.add_argument("--max-steps", type=int, default=None)
    ds.add_argument(
        "--base", default="smollm2-135m", help="the student model the questions are for"
    )
    ds.add_argument(
        "--student-lora",
        default=None,
        metavar="ADAPTER",
        help="let the student (--base with this adapter) drive while the expert labels each "
        "scene it reaches (DAgger): the scenes its own mistakes lead to",
    )
    ds.set_defaults(func=_dataset)

    mg = actions.add_parser(
        "merge",
        help="join finished datasets into one (DAgger: train on every round's data)",
    )
    mg.add_argument("out", type=Path, help="the new dataset folder")
    mg.add_argument("sources", type=Path, nargs="+", help="finished dataset folders")
    mg.set_defaults(func=_merge)

    tr = actions.add_parser("train", help="fine-tune a packaged model (LoRA) on a dataset")
    tr.add_argument("dataset", type=Path)
    tr.add_argument("out", type=Path, help="the run folder (a rerun resumes it)")
    tr.add_argument("--base", default="smollm2-135m", help="packaged model name or GGUF path")
    tr.add_argument("--rank", type=int, default=16, help="LoRA rank; 0: full fine-tuning")
    tr.add_argument("--alpha", type=int, default=32)
    tr.add_argument("--lr", type=float, default=5e-4)
    tr.add_argument("--epochs", type=float, default=1.0)
    tr.add_argument("--batch", type=int, default=8, help="samples per optimizer step")
    tr.add_argument("--micro-batch", type=int, default=8, help="samples per forward pass")
    tr.add_argument("--max-samples", type=int, default=None)
    tr.add_argument(
        "--oversample",
        action="append",
        default=[],
        metavar="ACTION=K",
        help="repeat the samples of this action K times (repeatable), e.g. LANE_LEFT=3",
    )
    tr.add_argument(
        "--crash-window",
        type=int,
        default=0,
        metavar="K",
        help="also repeat the samples of each crashed episode's last K decisions (default 0)",
    )
    tr.add_argument(
        "--crash-repeats",
        type=int,
        default=3,
        metavar="R",
        help="how many times those samples count (default 3)",
    )
    tr.add_argument(
        "--repeat-source",
        action="append",
        default=[],
        metavar="SOURCE=K",
        help="repeat the samples of this source K times (repeatable), e.g. "
        "teacher-dagger-contrast=3 (the sources are in the dataset's dataset.json)",
    )
    tr.add_argument("--max-length", type=int, default=1024)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--threads", type=int, default=None)
    tr.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    tr.add_argument("--checkpoint-every", type=int, default=10)
    tr.add_argument(
        "--init",
        default=None,
        metavar="ADAPTER",
        help="start from this adapter: an earlier run's adapter folder, an exported .gguf "
        "adapter, or a distilled model's name (smollm2-135m-driver: the shipped one)",
    )
    tr.set_defaults(func=_train)

    ex = actions.add_parser(
        "export", help="convert a trained run to a GGUF LoRA adapter and check it agrees"
    )
    ex.add_argument("run", type=Path, help="a run folder written by 'dilu distill train'")
    ex.add_argument("out", type=Path, help="the .gguf adapter to write")
    ex.add_argument(
        "--check", type=int, default=40, help="validation prompts to compare torch and GGUF on"
    )
    ex.add_argument("--dataset", type=Path, default=None, help="default: the run's dataset")
    ex.add_argument(
        "--outtype",
        choices=["f16", "f32", "bf16", "q8_0"],
        default="f16",
        help="the adapter's tensor type (default f16; q8_0: round 2's adapter 7.6 MB, not 9.8)",
    )
    ex.set_defaults(func=_export)

    ma = actions.add_parser(
        "merge-adapter",
        help="merge a GGUF LoRA adapter into its base model: one GGUF file that decides faster",
    )
    ma.add_argument("adapter", help="a GGUF LoRA adapter, or a distilled model's name")
    ma.add_argument("out", type=Path, help="the merged .gguf model to write")
    ma.add_argument(
        "--base",
        default=None,
        help="packaged model name or GGUF path (default: a distilled model's own base, "
        "else smollm2-135m)",
    )
    ma.add_argument(
        "--outtype",
        choices=["q8_0", "f16", "f32"],
        default="q8_0",
        help="the merged weights' type (default q8_0: llama.cpp's fast CPU kernels)",
    )
    ma.set_defaults(func=_merge_adapter)

    bl = actions.add_parser(
        "blend",
        help="write the weighted sum of LoRA adapters as one adapter (weight-space blend)",
    )
    bl.add_argument("out", type=Path, help="the .gguf adapter to write")
    bl.add_argument("adapters", type=Path, nargs="+", help="GGUF LoRA adapters of one base")
    bl.add_argument(
        "--weights",
        type=float,
        nargs="+",
        default=None,
        help="one weight per adapter (default: equal weights summing to 1)",
    )
    bl.set_defaults(func=_blend)

    sc = actions.add_parser(
        "score",
        help="count how often adapters decide as the expert did on a dataset's held-out questions",
    )
    sc.add_argument("dataset", type=Path, help="a dataset folder (its questions are asked)")
    sc.add_argument(
        "adapters",
        nargs="*",
        help="GGUF LoRA adapters or distilled model names (none: the base model alone)",
    )
    sc.add_argument("--base", default="smollm2-135m", help="packaged model name or GGUF path")
    sc.add_argument("--split", choices=["validation", "train"], default="validation")
    sc.add_argument("--limit", type=int, default=None, help="ask only the first N questions")
    sc.add_argument("--max-tokens", type=int, default=48)
    sc.add_argument("--threads", type=int, default=None)
    sc.add_argument(
        "--flash-attn",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="llama.cpp's flash attention, as the eval configs' students drive (default: off, "
        "as the scores in docs/distill.md were measured)",
    )
    sc.add_argument("--json", action="store_true", help="print one JSON object per adapter")
    sc.set_defaults(func=_score)


def _dataset(args: argparse.Namespace) -> int:
    import functools

    from dilu.agent import DriverAgent
    from dilu.distill.dataset import (
        DatasetBuild,
        DistillSample,
        check_seeds,
        expert_samples,
        memory_samples,
        write_dataset,
    )
    from dilu.envs.highway import HighwayEnvironment
    from dilu.llm.llama_cpp import LlamaCppClient
    from dilu.memory.faiss_store import FaissMemoryStore
    from dilu.policy import Policy
    from dilu.progress import Progress
    from dilu.prompt import PromptStyle
    from dilu.teacher import TeacherDriver

    if args.seeds is None and not args.memory:
        raise ConfigError("give --seeds (expert episodes) or --memory (stores), or both")
    seeds = check_seeds(args.seeds or [], "dataset")
    held = check_seeds(args.validation_seeds, "validation")
    if not 0 <= args.explore < 1:
        raise ConfigError(f"--explore must be a probability below 1, got {args.explore}")
    if args.few_shot < 0:
        raise ConfigError(f"--few-shot must be >= 0, got {args.few_shot}")
    if not 0 <= args.contrast <= 1:
        raise ConfigError(f"--contrast must be a probability from 0 to 1, got {args.contrast}")
    if args.contrast and args.expert != "teacher":
        raise ConfigError(
            "--contrast needs --expert teacher: a contrast scene is a changed scene the "
            "simulator never held, so the look-ahead planner cannot judge it"
        )
    memories = [FaissMemoryStore.open(m) for m in args.memory]
    recall = memories[0] if memories and args.few_shot else None
    style = PromptStyle(description=args.description, risk_facts=args.description == "brief")
    settings = args.setting or ["lane-4-density-2"]
    episodes = seeds + held
    recipe = {
        "command": "dilu distill dataset",
        "expert": args.expert,
        "horizon": args.horizon if args.expert == "lookahead" else None,
        "seeds": f"{min(seeds)}-{max(seeds)} ({len(seeds)})" if seeds else None,
        "validation_seeds": held,
        "memories": [str(m) for m in args.memory],
        "settings": settings,
        "few_shot": args.few_shot,
        "description": args.description,
        "answer": args.answer,
        "explore": args.explore,
        "max_steps": args.max_steps,
        "base": args.base,
        "student_lora": args.student_lora,
    }
    if args.contrast:  # only when used: older recipes, and their resumes, stay as they were
        recipe["contrast"] = args.contrast
    # Claimed before any model loads: a finished dataset or someone's files are refused,
    # an unfinished build of the same options is resumed.
    build = DatasetBuild.open(args.out, recipe, episodes)
    # The student's client: it formats nothing here and loads its model only when asked.
    agent = DriverAgent(
        LlamaCppClient(args.base, preload=False), recall, few_shot=args.few_shot, prompt=style
    )
    explainer = TeacherDriver(reasoning=args.answer)
    student: Policy | None = None
    if args.student_lora is not None:
        student = DriverAgent(
            LlamaCppClient(args.base, lora=args.student_lora, max_tokens=64),
            None,
            few_shot=0,
            prompt=style,
            name="student",
        )

    def samples() -> Iterator[DistillSample]:
        for store in memories:
            yield from memory_samples(agent, store, explainer=explainer)
        if not episodes:
            return
        logged = build.logged()
        before = sum(len(logged.get(setting, [])) for setting in settings)
        with Progress(len(episodes) * len(settings), label="episodes", done=before) as bar:
            if before:
                bar.print(f"resuming: {before} episodes logged in {args.out}/partial")
            for setting in settings:
                done = logged.get(setting, [])
                for episode in done:
                    yield from episode.samples
                if len(done) == len(episodes):
                    continue
                env = HighwayEnvironment(setting)
                with env:
                    teacher = TeacherDriver()
                    expert: Policy = teacher
                    if args.expert == "lookahead":
                        from dilu.distill.experts import LookaheadPlanner

                        expert = LookaheadPlanner(env, teacher, horizon=args.horizon)
                    yield from expert_samples(  # noqa: B023 - consumed here, at once
                        agent,
                        expert,
                        explainer,
                        env,
                        episodes,
                        source=args.expert if student is None else f"{args.expert}-dagger",
                        explore=args.explore,
                        driver=student,
                        max_steps=args.max_steps,
                        progress=lambda done, total: bar.advance(),
                        skip=len(done),
                        explore_state=done[-1].explore_state if done else None,
                        on_episode=functools.partial(build.record, setting),
                        contrast=args.contrast,
                    )

    report = write_dataset(args.out, samples(), held, recipe=recipe)
    build.finish()
    _print_report(report, args.out)
    return 0


def _print_report(report: DatasetReport, out: Path) -> None:
    for split, info in report.splits.items():
        balance = ", ".join(f"{a} {n}" for a, n in info.actions.items())
        print(f"{split}: {info.samples} samples from {info.seeds} seeds ({balance})")
    print(f"dropped {report.duplicates_dropped} repeated prompts; wrote {out}")


def _merge(args: argparse.Namespace) -> int:
    from dilu.distill.dataset import merge_datasets

    _print_report(merge_datasets(args.out, args.sources), args.out)
    return 0


def _oversample(items: list[str]) -> dict[str, int]:
    found = _repeats(items, "--oversample", "ACTION=K", "LANE_LEFT=3")
    return {name.upper(): times for name, times in found.items()}


def _repeats(items: list[str], flag: str, form: str, example: str) -> dict[str, int]:
    out: dict[str, int] = {}
    for item in items:
        name, sep, times = item.partition("=")
        if not sep or not times.strip().isdigit():
            raise ConfigError(f"{flag} takes {form} (e.g. {example}), got {item!r}")
        out[name.strip()] = int(times)
    return out


def _train(args: argparse.Namespace) -> int:
    from dilu.distill.train import TrainingConfig, train
    from dilu.progress import Progress

    oversample = _oversample(args.oversample)
    source_repeats = _repeats(
        args.repeat_source, "--repeat-source", "SOURCE=K", "teacher-dagger-contrast=3"
    )
    try:
        config = TrainingConfig(
            base_model=args.base,
            lora_rank=args.rank,
            lora_alpha=args.alpha,
            learning_rate=args.lr,
            epochs=args.epochs,
            batch_size=args.batch,
            micro_batch=min(args.micro_batch, args.batch),
            max_samples=args.max_samples,
            oversample=oversample,
            crash_window=args.crash_window,
            crash_repeats=args.crash_repeats,
            source_repeats=source_repeats,
            max_length=args.max_length,
            seed=args.seed,
            threads=args.threads,
            device=args.device,
            checkpoint_every=args.checkpoint_every,
            init_adapter=str(args.init) if args.init else None,
        )
    except ValueError as exc:
        raise ConfigError(f"bad training option: {exc}") from None
    bar: Progress | None = None

    def on_step(entry, total):  # type: ignore[no-untyped-def]
        nonlocal bar
        if bar is None:
            bar = Progress(total, label="steps", done=entry.step - 1)
        bar.advance()
        if entry.step % 10 == 0:
            bar.print(f"step {entry.step}/{total}: loss {entry.loss:.3f}")

    try:
        report = train(args.dataset, args.out, config, on_step=on_step)
    finally:
        if bar is not None:
            bar.close()
    print(
        f"trained {report.steps} steps on {report.samples} samples in "
        f"{report.train_seconds / 60:.1f} min: loss {report.first_loss:.3f} -> "
        f"{report.final_loss:.3f}, validation {report.validation_loss}; "
        f"adapter in {report.adapter_dir}"
    )
    return 0


def _export(args: argparse.Namespace) -> int:
    from dilu.distill.export import check_agreement, export_adapter

    record = export_adapter(args.run, args.out, outtype=args.outtype)
    print(f"wrote {args.out} ({record.bytes / 1e6:.1f} MB, sha256 {record.sha256[:12]})")
    if args.check:
        agreement = check_agreement(args.run, args.out, dataset=args.dataset, limit=args.check)
        print(json.dumps(agreement.model_dump(), indent=2), file=sys.stdout)
    return 0


def _merge_adapter(args: argparse.Namespace) -> int:
    from dilu.llm.merge_adapter import merge_adapter
    from dilu.llm.models import DISTILLED_MODELS, resolve_model_path

    adapter, base = args.adapter, args.base
    if adapter in DISTILLED_MODELS:
        model = DISTILLED_MODELS[adapter]
        adapter, base = model.adapter_path, base or model.base
    merged = merge_adapter(
        resolve_model_path(base or "smollm2-135m"), adapter, args.out, outtype=args.outtype
    )
    print(
        f"wrote {merged.path} ({merged.size / 1e6:.1f} MB, sha256 {merged.sha256[:12]}): "
        f"{merged.merged_tensors} weights took the rank-{merged.rank} update x {merged.scale:g}; "
        f"load it with --model-path {merged.path}"
    )
    return 0


def _blend(args: argparse.Namespace) -> int:
    from dilu.distill.blend import blend_adapters

    record = blend_adapters(args.adapters, args.weights, args.out)
    parts = ", ".join(f"{Path(s.file).name} x {s.weight:g}" for s in record.sources)
    print(
        f"wrote {args.out} (rank {record.rank}, {record.bytes / 1e6:.1f} MB, sha256 "
        f"{record.sha256[:12]}): {parts}"
    )
    return 0


def _score(args: argparse.Namespace) -> int:
    from dilu.distill.score import score_adapter

    for adapter in args.adapters or [None]:
        score = score_adapter(
            args.dataset,
            adapter,
            base=args.base,
            split=args.split,
            limit=args.limit,
            max_tokens=args.max_tokens,
            n_threads=args.threads,
            flash_attn=args.flash_attn,
        )
        if args.json:
            print(score.model_dump_json())
            continue
        answered = ", ".join(f"{k} {v}" for k, v in sorted(score.actions.items()))
        print(
            f"{score.model}: {score.expert} of {score.prompts} {score.split} questions as "
            f"the expert decided, {score.parsed} parsed, {score.seconds_per_answer:.2f} s "
            f"each; answered {answered}"
        )
    return 0
