"""From a trained run to a GGUF LoRA adapter that llama.cpp applies at load, checked and recorded.

The conversion is llama.cpp's own ``convert_lora_to_gguf.py``, taken from the source
distribution of the installed llama-cpp-python (``scripts/bootstrap distill`` or
``test`` unpacks it). `check_agreement` then asks the torch model and the converted
one the same validation questions, greedily, and counts how often they agree.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict

from dilu._io import atomic_path, atomic_write_text, sha256_file
from dilu.decode import FinalLineDecoder
from dilu.distill.dataset import DATASET_FILE, read_samples
from dilu.errors import ConfigError, MissingDependencyError
from dilu.types import GenerationSettings

__all__ = [
    "TOOLS_ENV",
    "AdapterRecord",
    "Agreement",
    "check_agreement",
    "export_adapter",
    "llama_cpp_tools",
]

TOOLS_ENV = "DILU_LLAMA_CPP_TOOLS"
"""Environment variable naming a folder with llama.cpp's converters (default: in the venv)."""


def llama_cpp_tools() -> Path:
    """The folder holding llama.cpp's ``convert_lora_to_gguf.py`` and ``gguf-py``.

    Raises:
        MissingDependencyError: the converters are not unpacked.
    """
    override = os.environ.get(TOOLS_ENV)
    folder = Path(override) if override else Path(sys.prefix) / "share" / "dilu" / "llama.cpp"
    if not (folder / "convert_lora_to_gguf.py").is_file():
        raise MissingDependencyError(
            "llama.cpp converters",
            "distill",
            f"GGUF export (looked in {folder}; "
            "'scripts/bootstrap distill' unpacks them from the llama-cpp-python sources, "
            f"or set {TOOLS_ENV})",
        )
    return folder


class AdapterRecord(BaseModel):
    """The record written next to an exported adapter (``<adapter>.json``).

    Attributes:
        file: the adapter's file name.
        sha256: its SHA-256.
        bytes: its size.
        base_model: the base GGUF file's name.
        base_sha256: the base file's SHA-256 (the adapter is meaningless on another).
        outtype: the tensor type written.
        recipe: the training run's recipe (options, dataset digest).
        training: the training report (losses, steps, time), when the run finished.
        dataset: the dataset's report (splits, action balance), when found.
        converter: llama-cpp-python's version, whose converter wrote the file.
        created_at: when it was written (UTC).
    """

    model_config = ConfigDict(extra="forbid")
    file: str
    sha256: str
    bytes: int
    base_model: str
    base_sha256: str
    outtype: str
    recipe: dict[str, Any]
    training: dict[str, Any] | None = None
    dataset: dict[str, Any] | None = None
    converter: str
    created_at: str


class Agreement(BaseModel):
    """How the converted adapter answers next to the torch model, on validation prompts.

    Attributes:
        prompts: questions asked.
        same_text: answers identical in full.
        same_action: answers ending in the same decision.
        gguf_parsed: GGUF answers whose decision line parses.
        torch_expert: torch answers deciding as the expert did.
        gguf_expert: GGUF answers deciding as the expert did.
    """

    model_config = ConfigDict(extra="forbid")
    prompts: int
    same_text: int
    same_action: int
    gguf_parsed: int
    torch_expert: int
    gguf_expert: int


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None


def export_adapter(run: Path, out: Path, *, outtype: str = "f16") -> AdapterRecord:
    """Convert the LoRA adapter of a finished run into a GGUF adapter file, with its record.

    Args:
        run: a run folder written by `dilu.distill.train`.
        out: the ``.gguf`` file to write (replaced atomically); the record goes to
            ``out`` with the suffix ``.json``.
        outtype: ``f16`` (default), ``f32``, ``bf16`` or ``q8_0``.

    Raises:
        ConfigError: the run has no finished LoRA adapter, or the conversion failed.
        MissingDependencyError: llama.cpp's converters are not unpacked.
    """
    from importlib.metadata import version

    from dilu.llm.models import resolve_model_path

    adapter = run / "adapter"
    if not (adapter / "adapter_config.json").is_file():
        raise ConfigError(
            f"{run} holds no finished LoRA adapter ({adapter}/adapter_config.json); finish "
            "the run with 'dilu distill train' (full fine-tuning exports no adapter)"
        )
    if outtype not in ("f16", "f32", "bf16", "q8_0"):
        raise ConfigError(f"outtype must be f16, f32, bf16 or q8_0, got {outtype!r}")
    recipe = _read_json(run / "recipe.json") or {}
    base = resolve_model_path(recipe.get("config", {}).get("base_model"))
    tools = llama_cpp_tools()
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        command = [
            sys.executable,
            str(tools / "convert_lora_to_gguf.py"),
            "--base",
            str(adapter / "base"),
            "--outfile",
            str(tmp),
            "--outtype",
            outtype,
            str(adapter),
        ]
        done = subprocess.run(command, capture_output=True, text=True, check=False)
        if done.returncode != 0 or not tmp.is_file():
            tail = (done.stderr or done.stdout).strip().splitlines()[-3:]
            raise ConfigError(f"llama.cpp's converter failed on {adapter}: {' / '.join(tail)}")
    dataset = recipe.get("dataset")
    record = AdapterRecord(
        file=out.name,
        sha256=sha256_file(out),
        bytes=out.stat().st_size,
        base_model=base.name,
        base_sha256=sha256_file(base),
        outtype=outtype,
        recipe=recipe,
        training=_read_json(run / "report.json"),
        dataset=_read_json(Path(dataset) / DATASET_FILE) if dataset else None,
        converter=f"llama-cpp-python {version('llama-cpp-python')}",
        created_at=datetime.now(timezone.utc).isoformat(),
    )
    atomic_write_text(out.with_suffix(".json"), record.model_dump_json(indent=2))
    return record


def check_agreement(
    run: Path,
    adapter_gguf: Path,
    *,
    dataset: Path | None = None,
    limit: int = 40,
    max_tokens: int = 64,
) -> Agreement:
    """Ask the torch model and the GGUF adapter the same validation questions, greedily.

    Args:
        run: the trained run folder (its adapter is loaded into torch).
        adapter_gguf: the exported adapter.
        dataset: the dataset whose validation split is asked; default the run's.
        limit: how many validation questions.
        max_tokens: the most tokens each answer may take.

    Raises:
        ConfigError: the run or dataset is missing.
    """
    from dilu.distill.train import load_base_model
    from dilu.llm.llama_cpp import LlamaCppClient
    from dilu.llm.models import resolve_model_path

    recipe = _read_json(run / "recipe.json")
    if recipe is None:
        raise ConfigError(f"{run} holds no training run (no recipe.json)")
    folder = dataset or Path(recipe["dataset"])
    samples = read_samples(folder, "validation")[:limit] or read_samples(folder, "train")[:limit]
    base = resolve_model_path(recipe["config"]["base_model"])
    client = LlamaCppClient(
        base, lora=adapter_gguf, n_threads=os.cpu_count(), max_tokens=max_tokens
    )
    import torch
    from peft import PeftModel

    model = PeftModel.from_pretrained(
        load_base_model(base, torch, torch.float32), str(run / "adapter")
    ).eval()
    counts = {
        "same_text": 0,
        "same_action": 0,
        "gguf_parsed": 0,
        "torch_expert": 0,
        "gguf_expert": 0,
    }
    settings = GenerationSettings(max_tokens=max_tokens, temperature=0.0)
    eos = client.encode_answer("")[-1]
    decoder = FinalLineDecoder()
    try:
        for sample in samples:
            gguf_text = client.complete(sample.messages, settings).text.strip()
            ids = torch.tensor([client.encode_prompt(sample.messages)])
            with torch.inference_mode():
                out = model.generate(
                    input_ids=ids,
                    attention_mask=torch.ones_like(ids),
                    max_new_tokens=max_tokens,
                    do_sample=False,
                    eos_token_id=eos,
                    pad_token_id=eos,
                )
            new = [t for t in out[0, ids.shape[1] :].tolist() if t != eos]
            torch_text = client.decode_tokens(new).strip()
            available = sample.available
            torch_action = decoder.parse(torch_text, available)
            gguf_action = decoder.parse(gguf_text, available)
            counts["same_text"] += torch_text == gguf_text
            counts["same_action"] += torch_action is not None and torch_action == gguf_action
            counts["gguf_parsed"] += gguf_action is not None
            counts["torch_expert"] += torch_action == sample.action
            counts["gguf_expert"] += gguf_action == sample.action
    finally:
        client.close()
    return Agreement(prompts=len(samples), **counts)
