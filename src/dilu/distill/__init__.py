"""System I: distil an expert (the teacher, a look-ahead planner, a memory) into a small model.

`expert_samples` and `memory_samples` turn expert rollouts and stored experiences into
chat samples whose prompts are exactly the questions a `DriverAgent` asks;
`write_dataset` splits them by seed and writes chat-format JSON Lines, and
`merge_datasets` joins the datasets of several DAgger rounds; `contrast_scene` moves one
vehicle of a scene until the expert decides otherwise (a pair about the gap); `train`
fine-tunes a packaged GGUF model on them (LoRA, resumable); `export_adapter` turns the
result into a GGUF LoRA adapter that `LlamaCppClient(lora=...)` applies at load, and
`blend_adapters` writes a weighted sum of such adapters as one; `score_adapter` counts
how often an adapter decides as the expert did on held-out questions.
docs/distill.md has the measured recipe.
"""

from __future__ import annotations

from dilu.distill.blend import BlendRecord, blend_adapters
from dilu.distill.contrast import contrast_scene
from dilu.distill.dataset import (
    DATASET_FILE,
    SPLIT_FILES,
    DatasetBuild,
    DatasetReport,
    DistillSample,
    expert_samples,
    last_decisions_before_crash,
    memory_samples,
    merge_datasets,
    read_samples,
    write_dataset,
)
from dilu.distill.experts import LookaheadPlanner
from dilu.distill.score import AdapterScore, score_adapter
from dilu.distill.train import TrainingConfig, TrainingReport, train

__all__ = [
    "AdapterScore",
    "BlendRecord",
    "DATASET_FILE",
    "SPLIT_FILES",
    "DatasetBuild",
    "DatasetReport",
    "DistillSample",
    "LookaheadPlanner",
    "TrainingConfig",
    "TrainingReport",
    "blend_adapters",
    "contrast_scene",
    "expert_samples",
    "memory_samples",
    "last_decisions_before_crash",
    "merge_datasets",
    "read_samples",
    "score_adapter",
    "train",
    "write_dataset",
]
