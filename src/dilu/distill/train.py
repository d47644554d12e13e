"""Fine-tuning a packaged GGUF model on a distillation dataset (LoRA or full), resumably.

The base model is a GGUF file (a packaged name or a path): transformers loads its
weights into torch, and the llama.cpp client that will later drive with the result
turns each sample into token ids, so training sees exactly the tokens inference
feeds and expects. The loss is on the answer's tokens only.

A run lives in one folder::

    recipe.json          the training options and the dataset's digest (a rerun must match)
    checkpoints/step-N/  the trainable weights, optimizer and progress after step N
    training.jsonl       one line per optimizer step: loss, learning rate, tokens, seconds
    adapter/             the result: a PEFT LoRA adapter (or the full model), and base/
    report.json          the final losses and timings

A checkpoint folder is written aside and renamed into place, so a run killed at any
moment resumes from its newest checkpoint with the same data order and random state.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import random
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from dilu._io import append_line, atomic_write, fsync_dir, read_lines
from dilu.distill.dataset import (
    SPLIT_FILES,
    DistillSample,
    dataset_digest,
    last_decisions_before_crash,
    read_samples,
)
from dilu.errors import ConfigError, MissingDependencyError
from dilu.types import Action

if TYPE_CHECKING:
    from dilu.llm.llama_cpp import LlamaCppClient

__all__ = [
    "ADAPTER_DIR",
    "LORA_TARGETS",
    "StepLog",
    "TrainingConfig",
    "TrainingReport",
    "answer_loss",
    "load_base_model",
    "tokenize_samples",
    "train",
]

logger = logging.getLogger(__name__)

ADAPTER_DIR = "adapter"
"""Where a finished run keeps its result."""

LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
"""The projections LoRA adapts by default: attention and MLP of every layer."""

_RECIPE = "recipe.json"
_LOG = "training.jsonl"
_REPORT = "report.json"
_CHECKPOINTS = "checkpoints"

StepCallback = Callable[["StepLog", int], None]


class TrainingConfig(BaseModel):
    """How to fine-tune. The defaults are the measured choice of docs/distill.md.

    Attributes:
        base_model: a packaged model name (``smollm2-135m``, ``gemma3-270m``) or a GGUF path.
        lora_rank: LoRA rank; 0 fine-tunes every weight but the embeddings instead.
        lora_alpha: LoRA scaling numerator (the update is scaled by alpha / rank).
        lora_targets: the module names LoRA adapts.
        learning_rate: AdamW's peak learning rate.
        weight_decay: AdamW weight decay.
        epochs: passes over the train split (fractions allowed).
        batch_size: samples per optimizer step.
        micro_batch: samples per forward pass (the step accumulates the rest).
        max_samples: use at most this many train samples (the first of a fixed shuffle).
        oversample: repeat the train samples of these actions this many times each
            (``{"LANE_LEFT": 3, "LANE_RIGHT": 3}``), so a rare decision weighs more; the
            repeats count towards the steps of an epoch. Empty: every sample once.
        crash_window: also repeat the train samples among the last this many decisions of
            every episode that ended in a crash (`last_decisions_before_crash`): the
            scenes that decided it. 0 (default): none.
        crash_repeats: how many times each of those samples counts (times its action's
            ``oversample``).
        source_repeats: repeat the train samples of these sources this many times each
            (``{"teacher-dagger-contrast": 3}``: the contrast scenes of a DAgger build),
            times the other repeats. Empty: every source once.
        max_length: drop samples longer than this many tokens.
        warmup_steps: linear warm-up steps before the cosine decay.
        seed: seeds the data order, LoRA's initialisation and dropout.
        threads: CPU threads for torch; ``None``: all cores.
        device: ``auto`` (CUDA when present), ``cpu`` or ``cuda``.
        bf16: compute in bfloat16 autocast (on CPU only where it pays; measured in the docs).
        checkpoint_every: optimizer steps between checkpoints.
        validation_samples: how many validation samples the final loss is measured on.
        init_adapter: start from this LoRA adapter instead of a fresh one (a second round
            of distillation continues the first): an earlier run's ``adapter`` folder, a
            GGUF adapter file that `export_adapter` wrote, or a distilled model's name
            (``smollm2-135m-driver``: the adapter the package ships).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    base_model: str = "smollm2-135m"
    lora_rank: int = Field(16, ge=0, le=512)
    lora_alpha: int = Field(32, gt=0)
    lora_targets: tuple[str, ...] = LORA_TARGETS
    learning_rate: float = Field(5e-4, gt=0, lt=1)
    weight_decay: float = Field(0.0, ge=0)
    epochs: float = Field(1.0, gt=0, le=100)
    batch_size: int = Field(8, ge=1, le=4096)
    micro_batch: int = Field(8, ge=1, le=4096)
    max_samples: int | None = Field(None, ge=1)
    oversample: dict[str, int] = Field(default_factory=dict)
    crash_window: int = Field(0, ge=0, le=100)
    crash_repeats: int = Field(3, ge=1, le=100)
    source_repeats: dict[str, int] = Field(default_factory=dict)
    max_length: int = Field(1024, ge=16)
    warmup_steps: int = Field(10, ge=0)
    seed: int = 0
    threads: int | None = Field(None, ge=1)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    bf16: bool = False
    checkpoint_every: int = Field(20, ge=1)
    validation_samples: int = Field(200, ge=0)
    init_adapter: str | None = None

    @field_validator("oversample")
    @classmethod
    def _known_actions(cls, value: dict[str, int]) -> dict[str, int]:
        names = [a.name for a in Action]
        for name, times in value.items():
            if name not in names:
                raise ValueError(f"oversample names {name!r}, not an action; use one of {names}")
            if not 1 <= times <= 100:
                raise ValueError(f"oversample {name} must be 1 to 100 repeats, got {times}")
        return dict(sorted(value.items()))

    @field_validator("source_repeats")
    @classmethod
    def _repeat_counts(cls, value: dict[str, int]) -> dict[str, int]:
        for name, times in value.items():
            if not name.strip():
                raise ValueError("source_repeats names an empty source")
            if not 1 <= times <= 100:
                raise ValueError(f"source_repeats {name} must be 1 to 100 repeats, got {times}")
        return dict(sorted(value.items()))

    @model_validator(mode="after")
    def _micro_fits(self) -> TrainingConfig:
        if self.micro_batch > self.batch_size:
            raise ValueError(
                f"micro_batch ({self.micro_batch}) cannot exceed batch_size ({self.batch_size})"
            )
        return self

    def recipe_digest(self) -> str:
        """A digest of every option that changes the result (threads and device do not)."""
        data = self.model_dump(exclude={"threads", "device", "checkpoint_every"})
        # Runs recorded before these options existed keep their digest.
        if not self.oversample:
            del data["oversample"]
        if not self.crash_window:
            del data["crash_window"], data["crash_repeats"]
        if not self.source_repeats:
            del data["source_repeats"]
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


class StepLog(BaseModel):
    """One optimizer step of a run (a line of ``training.jsonl``)."""

    model_config = ConfigDict(extra="forbid")
    step: int
    loss: float
    learning_rate: float
    tokens: int
    seconds: float


class TrainingReport(BaseModel):
    """What a finished run did.

    Attributes:
        out_dir: the run folder.
        adapter_dir: where the result is.
        base_model: the base trained on: a packaged model's name and file, such as
            ``smollm2-135m (SmolLM2-135M-Instruct.Q4_1.gguf)``, or the GGUF path given.
        steps: optimizer steps taken.
        samples: train samples used (after ``max_samples`` and ``max_length``; an
            oversampled sample counts once per repeat).
        skipped_too_long: samples dropped for exceeding ``max_length``.
        first_loss: mean answer loss of the first step.
        final_loss: mean answer loss of the last ten steps.
        validation_loss: mean answer loss on the validation samples, if any.
        train_seconds: time spent in steps, this run and any it resumed.
        resumed_from: the step this run resumed from, if it did.
        trainable_parameters: parameters trained.
        config: the options.
    """

    model_config = ConfigDict(extra="forbid")
    out_dir: str
    adapter_dir: str
    base_model: str
    steps: int
    samples: int
    skipped_too_long: int
    first_loss: float | None
    final_loss: float | None
    validation_loss: float | None
    train_seconds: float
    resumed_from: int | None
    trainable_parameters: int
    config: TrainingConfig


@dataclass(frozen=True)
class _Encoded:
    ids: list[int]
    prompt_tokens: int


def _require_torch() -> Any:
    try:
        import peft  # noqa: F401
        import torch
        import transformers  # noqa: F401
    except ImportError as exc:
        raise MissingDependencyError(
            exc.name or "torch", "distill", "Fine-tuning (dilu.distill.train)"
        ) from exc
    return torch


def tokenize_samples(
    client: LlamaCppClient, samples: Sequence[DistillSample], max_length: int
) -> tuple[list[_Encoded], int]:
    """Each sample's token ids as ``client`` feeds and reads them, and how many were too long."""
    out: list[_Encoded] = []
    skipped = 0
    for sample in samples:
        prompt = client.encode_prompt(sample.messages)
        answer = client.encode_answer(sample.answer)
        if len(prompt) + len(answer) > max_length:
            skipped += 1
            continue
        out.append(_Encoded(prompt + answer, len(prompt)))
    return out, skipped


def _portable_base(name: str, path: Path) -> str:
    """A report's name for the base: a packaged model's name and file, not its install path."""
    from dilu.llm.models import PACKAGED_MODELS

    return f"{name} ({path.name})" if name in PACKAGED_MODELS else str(path)


def load_base_model(path: Path, torch: Any, dtype: Any) -> Any:
    """The torch model of a GGUF file, through transformers' GGUF reader (dequantised)."""
    from transformers import AutoModelForCausalLM

    logger.info("loading %s into torch (dequantising; a minute or more)", path.name)
    try:
        return AutoModelForCausalLM.from_pretrained(
            str(path.parent), gguf_file=path.name, torch_dtype=dtype
        )
    except (ValueError, OSError, KeyError) as exc:
        raise ConfigError(
            f"transformers cannot load {path} for training ({exc}); use a GGUF of an "
            "architecture transformers reads (llama, gemma3, ...)"
        ) from exc


def train(
    dataset: Path,
    out_dir: Path,
    config: TrainingConfig | None = None,
    *,
    on_step: StepCallback | None = None,
    stop_after: int | None = None,
) -> TrainingReport:
    """Fine-tune ``config.base_model`` on the dataset folder ``dataset`` into ``out_dir``.

    Rerunning with the same folder resumes from its newest checkpoint; the options and
    the dataset must be the same as the first time.

    Args:
        dataset: a folder written by `dilu.distill.write_dataset`.
        out_dir: the run folder (created; resumed when it holds a run).
        config: the options; defaults to `TrainingConfig()`.
        on_step: called after each optimizer step with its log and the total steps.
        stop_after: stop (after checkpointing) once this many steps are done in all,
            as if killed; the next call resumes. For tests and time-boxed runs.

    Raises:
        ConfigError: the dataset or options are unusable, or ``out_dir`` holds a run
            with another recipe.
        MissingDependencyError: torch, transformers or peft is not installed.
    """
    from dilu.llm.llama_cpp import LlamaCppClient
    from dilu.llm.models import resolve_model_path

    config = config or TrainingConfig()
    torch = _require_torch()
    base_path = resolve_model_path(config.base_model)
    recipe: dict[str, Any] = {
        "config": config.model_dump(mode="json"),
        "recipe_digest": config.recipe_digest(),
        "dataset": str(dataset),
        "dataset_digest": dataset_digest(dataset),
        "base_model_file": base_path.name,
    }
    if config.init_adapter is not None:
        recipe["init_adapter_sha256"] = _init_digest(config.init_adapter)
    samples = read_samples(dataset, "train")
    sources = {s.source for s in samples}
    missing = sorted(set(config.source_repeats) - sources)
    if missing:
        raise ConfigError(
            f"source_repeats names {missing}, which no train sample of {dataset} has; "
            f"its sources are {sorted(sources)}"
        )
    _claim(out_dir, recipe)

    order = list(range(len(samples)))
    random.Random(config.seed).shuffle(order)
    if config.max_samples is not None:
        order = order[: config.max_samples]
    deciding = last_decisions_before_crash(samples, config.crash_window)
    if config.crash_window:
        logger.info(
            "%d train samples lie among the last %d decisions before a crash; each counts %d times",
            len(deciding),
            config.crash_window,
            config.crash_repeats,
        )
    order = [
        i
        for i in order
        for _ in range(
            config.oversample.get(samples[i].action.name, 1)
            * (config.crash_repeats if i in deciding else 1)
            * config.source_repeats.get(samples[i].source, 1)
        )
    ]
    client = LlamaCppClient(base_path, n_ctx=max(config.max_length, 512), n_threads=1)
    try:
        encoded, skipped = tokenize_samples(client, [samples[i] for i in order], config.max_length)
        validation: list[_Encoded] = []
        if config.validation_samples and (dataset / SPLIT_FILES["validation"]).is_file():
            held = read_samples(dataset, "validation")
            random.Random(config.seed + 1).shuffle(held)
            validation, _ = tokenize_samples(
                client, held[: config.validation_samples], config.max_length
            )
    finally:
        client.close()
    if not encoded:
        raise ConfigError(f"no train sample of {dataset} fits in max_length={config.max_length}")

    threads = config.threads or os.cpu_count() or 1
    torch.set_num_threads(threads)
    device = _device(torch, config.device)
    torch.manual_seed(config.seed)
    model = load_base_model(base_path, torch, torch.float32)
    model = _trainable(model, config, torch)
    model.to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    trainable = sum(p.numel() for p in params)
    optimizer = torch.optim.AdamW(params, lr=config.learning_rate, weight_decay=config.weight_decay)
    total_steps = max(1, math.ceil(len(encoded) * config.epochs / config.batch_size))
    schedule = _schedule(config.warmup_steps, total_steps)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)

    step, spent = 0, 0.0
    checkpoint = _newest_checkpoint(out_dir)
    if checkpoint is not None:
        step, spent = _restore(checkpoint, model, optimizer, scheduler, torch)
        logger.info("resuming %s from step %d", out_dir, step)
    logs = _read_log(out_dir, step)
    if len(read_lines(out_dir / _LOG)) != len(logs):
        # A killed run logged steps past its checkpoint; they are done again now.
        with atomic_write(out_dir / _LOG) as f:
            f.write(b"".join(entry.model_dump_json().encode() + b"\n" for entry in logs))
    plan = _plan(len(encoded), config, total_steps)
    pad = 0
    model.train()
    while step < total_steps and (stop_after is None or step < stop_after):
        started = time.perf_counter()
        batch = [encoded[i] for i in plan[step]]
        optimizer.zero_grad(set_to_none=True)
        answer_tokens = sum(len(e.ids) - e.prompt_tokens for e in batch)
        loss_sum = 0.0
        for chunk in _micro_batches(batch, config.micro_batch):
            ids, labels, mask = _collate(chunk, pad, torch, device)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=config.bf16):
                loss = answer_loss(model, ids, labels, mask, torch)
            (loss / answer_tokens).backward()
            loss_sum += float(loss.detach())
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()
        scheduler.step()
        step += 1
        seconds = time.perf_counter() - started
        spent += seconds
        entry = StepLog(
            step=step,
            loss=loss_sum / answer_tokens,
            learning_rate=float(scheduler.get_last_lr()[0]),
            tokens=sum(len(e.ids) for e in batch),
            seconds=seconds,
        )
        append_line(out_dir / _LOG, entry.model_dump_json())
        logs.append(entry)
        if on_step is not None:
            on_step(entry, total_steps)
        if step % config.checkpoint_every == 0 or step == total_steps or step == stop_after:
            _save_checkpoint(out_dir, step, spent, model, optimizer, scheduler, torch)

    adapter = out_dir / ADAPTER_DIR
    validation_loss = None
    if step >= total_steps:
        model.eval()
        validation_loss = _mean_loss(model, validation, config.micro_batch, torch, device)
        _save_result(model, adapter, config)
    report = TrainingReport(
        out_dir=str(out_dir),
        adapter_dir=str(adapter),
        base_model=_portable_base(config.base_model, base_path),
        steps=step,
        samples=len(encoded),
        skipped_too_long=skipped,
        first_loss=logs[0].loss if logs else None,
        final_loss=sum(x.loss for x in logs[-10:]) / len(logs[-10:]) if logs else None,
        validation_loss=validation_loss,
        train_seconds=spent,
        resumed_from=checkpoint_step(checkpoint) if checkpoint is not None else None,
        trainable_parameters=trainable,
        config=config,
    )
    if step >= total_steps:
        with atomic_write(out_dir / _REPORT) as f:
            f.write(report.model_dump_json(indent=2).encode())
    return report


def _claim(out_dir: Path, recipe: dict[str, Any]) -> bool:
    """Create the run folder, or check that the run it holds has this recipe."""
    from dilu.distill.folders import claim_folder

    keys = ("recipe_digest", "dataset_digest", "base_model_file", "init_adapter_sha256")
    return claim_folder(
        out_dir,
        out_dir / _RECIPE,
        recipe,
        lambda held: [k for k in keys if held.get(k) != recipe.get(k)],
        kind="training run",
        held_as="a training run",
        resume="resume it with the same options and dataset",
    )


def _device(torch: Any, choice: str) -> Any:
    if choice == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device='cuda' but torch sees no CUDA device; use 'auto' or 'cpu'")
    if choice == "cpu" or (choice == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    return torch.device("cuda")


def _trainable(model: Any, config: TrainingConfig, torch: Any) -> Any:
    for p in model.parameters():
        p.requires_grad_(False)
    if config.lora_rank == 0:
        embeddings = {id(model.get_input_embeddings().weight)}
        out = model.get_output_embeddings()
        if out is not None:
            embeddings.add(id(out.weight))
        for p in model.parameters():
            if id(p) not in embeddings:
                p.requires_grad_(True)
        return model
    from peft import LoraConfig, PeftModel, get_peft_model

    gguf_init = _gguf_init(config.init_adapter) if config.init_adapter is not None else None
    if config.init_adapter is not None and gguf_init is None:
        folder = Path(config.init_adapter)
        if not (folder / "adapter_config.json").is_file():
            raise ConfigError(
                f"{folder} holds no LoRA adapter (no adapter_config.json); pass an earlier "
                "run's adapter folder, a GGUF adapter file or a distilled model's name"
            )
        held = json.loads((folder / "adapter_config.json").read_text())
        if held.get("r") != config.lora_rank:
            raise ConfigError(
                f"{folder} is a rank-{held.get('r')} adapter; train it on with lora_rank="
                f"{held.get('r')}"
            )
        return PeftModel.from_pretrained(model, str(folder), is_trainable=True)
    names = {n.rsplit(".", 1)[-1] for n, _ in model.named_modules()}
    targets = [t for t in config.lora_targets if t in names]
    if not targets:
        raise ConfigError(
            f"none of lora_targets {list(config.lora_targets)} is a module of this model"
        )
    lora = LoraConfig(
        r=config.lora_rank,
        lora_alpha=config.lora_alpha,
        target_modules=targets,
        lora_dropout=0.0,
        bias="none",
        task_type="CAUSAL_LM",
    )
    if gguf_init is None:
        return get_peft_model(model, lora)
    from dilu.distill.gguf_lora import load_gguf_lora, read_gguf_lora

    held_gguf = read_gguf_lora(gguf_init)
    if held_gguf.rank != config.lora_rank or held_gguf.alpha != config.lora_alpha:
        raise ConfigError(
            f"{gguf_init} is a rank-{held_gguf.rank} adapter with alpha {held_gguf.alpha:g}; "
            f"train it on with lora_rank={held_gguf.rank} and lora_alpha={held_gguf.alpha:g}"
        )
    peft_model = get_peft_model(model, lora)
    load_gguf_lora(peft_model, held_gguf, torch)
    return peft_model


def _init_digest(init: str) -> str | None:
    """The SHA-256 of the adapter weights ``init`` names (a name's file can change)."""
    from dilu._io import sha256_file

    gguf = _gguf_init(init)
    weights = gguf if gguf is not None else Path(init) / "adapter_model.safetensors"
    return sha256_file(weights) if weights.is_file() else None


def _gguf_init(init: str) -> Path | None:
    """The GGUF adapter file ``init`` names (a distilled model or a ``.gguf`` path), if any."""
    from dilu.llm.models import DISTILLED_MODELS

    if init in DISTILLED_MODELS:
        return DISTILLED_MODELS[init].adapter_path
    path = Path(init)
    return path if path.suffix == ".gguf" else None


def _schedule(warmup: int, total: int) -> Callable[[int], float]:
    def factor(step: int) -> float:
        if warmup and step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total - warmup)
        return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

    return factor


def _plan(n: int, config: TrainingConfig, total_steps: int) -> list[list[int]]:
    """The sample indices of every step: epochs of fixed shuffles, cut into batches."""
    flat: list[int] = []
    epoch = 0
    while len(flat) < total_steps * config.batch_size:
        order = list(range(n))
        random.Random(config.seed * 1000 + epoch).shuffle(order)
        flat.extend(order)
        epoch += 1
    size = config.batch_size
    return [flat[i * size : (i + 1) * size] for i in range(total_steps)]


def _micro_batches(batch: list[_Encoded], size: int) -> list[list[_Encoded]]:
    ordered = sorted(batch, key=lambda e: len(e.ids))  # similar lengths pad less
    return [ordered[i : i + size] for i in range(0, len(ordered), size)]


def _collate(chunk: list[_Encoded], pad: int, torch: Any, device: Any) -> tuple[Any, Any, Any]:
    width = max(len(e.ids) for e in chunk)
    ids = torch.full((len(chunk), width), pad, dtype=torch.long)
    labels = torch.full((len(chunk), width), -100, dtype=torch.long)
    mask = torch.zeros((len(chunk), width), dtype=torch.long)
    for row, e in enumerate(chunk):
        n = len(e.ids)
        ids[row, :n] = torch.tensor(e.ids)
        labels[row, e.prompt_tokens : n] = torch.tensor(e.ids[e.prompt_tokens :])
        mask[row, :n] = 1
    return ids.to(device), labels.to(device), mask.to(device)


def answer_loss(model: Any, ids: Any, labels: Any, mask: Any, torch: Any) -> Any:
    """The summed cross-entropy of every answer token given the tokens before it.

    The output layer runs only where an answer token is predicted: with a vocabulary
    of 49,152 (SmolLM2) or 262,144 (Gemma 3) it would otherwise cost as much as the
    rest of the model for the prompt positions, whose predictions are never scored.
    """
    base = model.get_base_model() if hasattr(model, "get_base_model") else model
    hidden = base.get_decoder()(input_ids=ids, attention_mask=mask).last_hidden_state
    targets = labels[:, 1:]
    scored = targets != -100
    logits = base.get_output_embeddings()(hidden[:, :-1][scored]).float()
    cap = getattr(base.config, "final_logit_softcapping", None)
    if cap:
        logits = torch.tanh(logits / cap) * cap
    return torch.nn.functional.cross_entropy(logits, targets[scored], reduction="sum")


def _mean_loss(
    model: Any, items: list[_Encoded], micro: int, torch: Any, device: Any
) -> float | None:
    if not items:
        return None
    total, tokens = 0.0, 0
    with torch.inference_mode():
        for chunk in _micro_batches(items, micro):
            ids, labels, mask = _collate(chunk, 0, torch, device)
            total += float(answer_loss(model, ids, labels, mask, torch))
            tokens += sum(len(e.ids) - e.prompt_tokens for e in chunk)
    return total / tokens


def checkpoint_step(path: Path) -> int:
    """The step a checkpoint folder holds (``step-000040`` -> 40)."""
    return int(path.name.split("-", 1)[1])


def _newest_checkpoint(out_dir: Path) -> Path | None:
    folder = out_dir / _CHECKPOINTS
    if not folder.is_dir():
        return None
    done = sorted(
        (p for p in folder.iterdir() if p.name.startswith("step-") and (p / "state.json").exists()),
        key=checkpoint_step,
    )
    return done[-1] if done else None


def _save_checkpoint(
    out_dir: Path, step: int, spent: float, model: Any, optimizer: Any, scheduler: Any, torch: Any
) -> None:
    folder = out_dir / _CHECKPOINTS
    folder.mkdir(exist_ok=True)
    final = folder / f"step-{step:06d}"
    tmp = folder / f".tmp-step-{step:06d}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    weights = {n: p.detach().cpu() for n, p in model.named_parameters() if p.requires_grad}
    torch.save(weights, tmp / "weights.pt")
    torch.save(optimizer.state_dict(), tmp / "optimizer.pt")
    state = {
        "step": step,
        "train_seconds": spent,
        "scheduler": scheduler.state_dict(),
        "torch_rng": torch.get_rng_state().tolist(),
    }
    with open(tmp / "state.json", "w", encoding="utf-8") as f:
        json.dump(state, f)
    for name in ("weights.pt", "optimizer.pt", "state.json"):
        fd = os.open(tmp / name, os.O_RDONLY)
        os.fsync(fd)
        os.close(fd)
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    fsync_dir(folder)
    for old in folder.iterdir():
        if old != final and (old.name.startswith("step-") or old.name.startswith(".tmp-step-")):
            shutil.rmtree(old, ignore_errors=True)


def _restore(
    folder: Path, model: Any, optimizer: Any, scheduler: Any, torch: Any
) -> tuple[int, float]:
    try:
        state = json.loads((folder / "state.json").read_text())
        weights = torch.load(folder / "weights.pt", weights_only=True)
        optimizer.load_state_dict(torch.load(folder / "optimizer.pt", weights_only=True))
    except (OSError, ValueError, RuntimeError) as exc:
        raise ConfigError(
            f"checkpoint {folder} is unreadable ({exc}); delete it to resume from the one before"
        ) from exc
    named = dict(model.named_parameters())
    missing = set(weights) ^ {n for n, p in named.items() if p.requires_grad}
    if missing:
        raise ConfigError(f"checkpoint {folder} does not match this model ({sorted(missing)[:3]})")
    with torch.no_grad():
        for name, value in weights.items():
            named[name].copy_(value)
    scheduler.load_state_dict(state["scheduler"])
    torch.set_rng_state(torch.tensor(state["torch_rng"], dtype=torch.uint8))
    return int(state["step"]), float(state["train_seconds"])


def _read_log(out_dir: Path, upto: int) -> list[StepLog]:
    """The logged steps up to ``upto`` (a killed run may have logged past its checkpoint)."""
    logs: list[StepLog] = []
    for line in read_lines(out_dir / _LOG):
        try:
            entry = StepLog.model_validate_json(line)
        except ValidationError:
            continue
        if entry.step <= upto:
            logs.append(entry)
    return logs


def _save_result(model: Any, adapter: Path, config: TrainingConfig) -> None:
    """Write the adapter (or the full model) and the base model's config beside it."""
    tmp = adapter.with_name(f".{adapter.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    # transformers and peft name the base by the folder it was loaded from, which the
    # model card, config.json and so the GGUF's metadata repeat: name it as dilu does
    # instead, so no file written holds this machine's paths.
    public_name = Path(config.base_model).name
    base = model.get_base_model() if config.lora_rank else model
    base.config._name_or_path = base.name_or_path = public_name
    if config.lora_rank:
        model.peft_config["default"].base_model_name_or_path = public_name
        model.save_pretrained(str(tmp))
    else:
        model.save_pretrained(str(tmp / "model"))
    # The converters read the architecture from config.json; a model loaded from GGUF
    # records no architecture and a quantisation it no longer has.
    config_out = base.config.to_dict()
    config_out["architectures"] = [type(base).__name__]
    config_out.pop("quantization_config", None)
    (tmp / "base").mkdir(parents=True, exist_ok=True)
    (tmp / "base" / "config.json").write_text(json.dumps(config_out, indent=2, default=str))
    if adapter.exists():
        shutil.rmtree(adapter)
    os.rename(tmp, adapter)
    fsync_dir(adapter.parent)
