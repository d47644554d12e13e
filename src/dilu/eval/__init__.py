"""Evaluation: the paper's protocol as an API, runners, metrics, plots and videos.

`evaluate` runs drivers on settings and seeds and returns an `EvaluationReport`;
`run_experiment` does the same for an `ExperimentConfig` read by `load_config`
(what ``dilu eval CONFIG`` runs). Plots live in `dilu.eval.plots` and the RL
baseline in `dilu.eval.rl`, which load matplotlib and stable-baselines3 on use.
"""

from __future__ import annotations

from dilu.eval.baselines import idle_agent, rl_agent, teacher_agent
from dilu.eval.config import (
    AgentSpec,
    ExperimentConfig,
    RunnerSpec,
    VideoSpec,
    baseline_specs,
    load_config,
    parse_config,
)
from dilu.eval.memory import memory_subset
from dilu.eval.paired import (
    PairedComparison,
    mcnemar_exact,
    paired_comparison,
    paired_table,
    wilcoxon_signed_rank,
)
from dilu.eval.protocol import evaluate, run_experiment, select_agents
from dilu.eval.report import (
    VOLATILE_FIELDS,
    AgentInfo,
    EpisodeRecord,
    EvaluationReport,
    Quartiles,
    Summary,
    task_fingerprint,
    wilson_interval,
)
from dilu.eval.reuse import CopiedEpisodes, copy_episodes
from dilu.eval.runner import (
    EpisodeTask,
    ProcessRunner,
    RayRunner,
    Runner,
    SequentialRunner,
    ThreadRunner,
    highway_env,
    make_runner,
)
from dilu.llm.specs import EmbeddedLLMSpec, OpenAILLMSpec, ScriptedLLMSpec

__all__ = [
    "VOLATILE_FIELDS",
    "AgentInfo",
    "AgentSpec",
    "CopiedEpisodes",
    "EmbeddedLLMSpec",
    "EpisodeRecord",
    "EpisodeTask",
    "EvaluationReport",
    "ExperimentConfig",
    "OpenAILLMSpec",
    "PairedComparison",
    "ProcessRunner",
    "Quartiles",
    "RayRunner",
    "Runner",
    "RunnerSpec",
    "ScriptedLLMSpec",
    "SequentialRunner",
    "Summary",
    "ThreadRunner",
    "VideoSpec",
    "baseline_specs",
    "copy_episodes",
    "evaluate",
    "highway_env",
    "idle_agent",
    "load_config",
    "make_runner",
    "mcnemar_exact",
    "memory_subset",
    "paired_comparison",
    "paired_table",
    "parse_config",
    "rl_agent",
    "run_experiment",
    "select_agents",
    "task_fingerprint",
    "teacher_agent",
    "wilcoxon_signed_rank",
    "wilson_interval",
]
