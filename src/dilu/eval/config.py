"""The experiment config schema, as data: which agents, memories, shots, settings and seeds.

An `AgentSpec` describes a driver and a `RunnerSpec` where episodes run; `dilu.build`
makes them (`build_agent`, a fresh agent for every episode, in the worker that runs
it; `build_runner`). `ExperimentConfig` is what ``dilu eval CONFIG`` reads from a TOML
or JSON file (docs/evaluation.md).
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Iterable, Mapping
from itertools import product
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from dilu.config import DEFAULT_INTENTION, PROTOCOL_SEEDS, SETTINGS, HighwaySetting, resolve_setting
from dilu.describe.highway import DescriptionStyle
from dilu.errors import ConfigError
from dilu.eval.report import AgentInfo, Detail, fingerprint
from dilu.fast_path import FastPath
from dilu.llm.specs import EmbeddedLLMSpec, LLMSpec, OpenAILLMSpec, ScriptedLLMSpec
from dilu.prompt import PromptStyle, ShotOrder
from dilu.specs import SEED_MEMORY, DriverSpec, GuardSpec, MemorySpec
from dilu.types import ExperienceKind

__all__ = [
    "AgentKind",
    "AgentSpec",
    "BaselineKind",
    "DEFAULT_RL_MODEL",
    "ExperimentConfig",
    "RunnerKind",
    "RunnerSpec",
    "VideoSpec",
    "baseline_specs",
    "load_config",
    "parse_config",
]

AgentKind = Literal["idle", "teacher", "rl", "dilu"]
BaselineKind = Literal["idle", "teacher", "rl"]
RunnerKind = Literal["sequential", "thread", "process", "ray"]
EnvId = Literal["highway-v0", "highway-fast-v0"]

DEFAULT_RL_MODEL = ".models/rl/dqn-lane-4-density-2.zip"
"""Where ``scripts/train_rl.py`` saves the RL baseline, and where configs look for it."""

_BASELINE_NAMES: dict[str, str] = {"idle": "always-idle", "teacher": "teacher", "rl": "rl-dqn"}


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class AgentSpec(_Spec):
    """One driver of an evaluation, as data; `dilu.build.build_agent` makes a fresh one.

    Memory subsets take the store's experiences in insertion order (optionally only
    those of ``memory_kinds``) and keep the first ``memory_size``; the same store and
    size always give the same subset.

    Attributes:
        name: the name results carry; unique within an evaluation.
        kind: ``idle`` (always IDLE), ``teacher`` (the rule-based expert), ``rl``
            (a stable-baselines3 policy) or ``dilu`` (the LLM agent).
        llm: the DiLu agent's model (default: embedded).
        memory: the DiLu agent's experience store: a directory, ``"seed"`` for the
            shipped seed experiences, or ``None`` for zero-shot.
        memory_size: how many experiences of ``memory`` to use; ``None`` is all of
            them, 0 is zero-shot.
        memory_kinds: use only experiences of these kinds (seed, success, correction).
        memory_extra: after the first ``memory_size``, also the next ``n`` experiences of
            each kind named (a TOML table, ``{success = 12, correction = 6}``), in
            insertion order: the paper's reflection ablation, which adds success
            memories and corrections to 20 initial ones. Needs ``memory_size``.
        shots: experiences recalled into each prompt.
        intention: the driving intention stated in every question.
        risk_facts: add gaps, closing speeds and time to collision to the description.
        description: ``"full"`` (default), ``"compact"`` or ``"brief"``: the prompt
            style (`dilu.prompt.PromptStyle`); compact puts the scene in short lines and
            the actions on one line (`HighwayDescriptor` ``style``), with the action
            meanings in the system text and the recalled examples described the same
            way, for fewer prompt tokens per decision.
        fast_path: act on close, agreeing recalled experiences without the LLM
            (`dilu.FastPath`); ``true`` uses its defaults, a table sets ``min_score``
            and ``min_agree``. Needs a memory.
        safety: veto plainly unsafe actions with the teacher's physics check
            (`dilu.SafetyGuard`) before they run; ``"strict"`` also vetoes safe actions
            that fall short of the teacher's own margins (``SafetyGuard(strict=True)``).
        shot_order: how recalled examples are laid out: ``"stable"`` (default, oldest
            first), ``"reuse"`` or ``"similarity"`` (the most similar next to the
            question, as the paper's order reversed); see `dilu.prompt.PromptBuilder`.
        lessons: show a recalled correction's lesson with its reasoning (default
            ``true``); records made before lessons were shown name ``lessons = false``.
        sticky_margin: keep the previous prompt's examples while they score within this
            margin of the ``shots``-th best (`DriverAgent` ``sticky_margin``); fewer
            prompt tokens to process per decision. ``None`` (default): the nearest.
        max_llm_failures: stop the evaluation once this many decisions in a row fail
            with the same kind of LLM error (`DriverAgent` ``max_llm_failures``; a
            refused key stops at once); 0 never stops. The episode that stops is not
            recorded, so a rerun after fixing the model or server runs it. Not part of
            the agent's fingerprint: it changes no recorded episode.
        model_path: the RL agent's saved model (``.zip``).
    """

    name: str = Field(min_length=1)
    kind: AgentKind
    llm: LLMSpec | None = None
    memory: str | None = None
    memory_size: int | None = Field(None, ge=0)
    memory_kinds: tuple[ExperienceKind, ...] | None = None
    memory_extra: tuple[tuple[ExperienceKind, int], ...] | None = None
    shots: int = Field(3, ge=0)
    intention: str = DEFAULT_INTENTION
    risk_facts: bool = False
    description: DescriptionStyle = "full"
    shot_order: ShotOrder = "stable"
    lessons: bool = True
    fast_path: bool | FastPath = False
    safety: bool | Literal["strict"] = False
    sticky_margin: float | None = Field(None, ge=0.0, le=2.0)
    max_llm_failures: int = Field(3, ge=0)
    model_path: str | None = None

    @field_validator("memory_extra", mode="before")
    @classmethod
    def _extra_as_pairs(cls, value: Any) -> Any:
        # A TOML table in the config; pairs in the spec, in the table's order.
        return tuple(value.items()) if isinstance(value, Mapping) else value

    @model_validator(mode="after")
    def _consistent(self) -> AgentSpec:
        if self.kind == "dilu":
            if self.model_path is not None:
                raise ValueError(f"agent {self.name!r}: model_path is for rl agents only")
            if self.memory_extra is not None:
                if self.memory_size is None:
                    raise ValueError(
                        f"agent {self.name!r}: memory_extra adds experiences after the first "
                        "memory_size ones; set memory_size (the initial memories) too"
                    )
                bad = [f"{k.value} = {n}" for k, n in self.memory_extra if n < 1]
                if bad or len({k for k, _ in self.memory_extra}) < len(self.memory_extra):
                    raise ValueError(
                        f"agent {self.name!r}: memory_extra takes each kind once with a count "
                        f"of at least 1, got {', '.join(bad) or 'a kind twice'}"
                    )
            if self.memory is None and self.memory_size:
                raise ValueError(
                    f"agent {self.name!r}: memory_size {self.memory_size} needs a memory "
                    "(a store directory or 'seed')"
                )
            if self.fast_path is not False and self.zero_shot:
                raise ValueError(
                    f"agent {self.name!r}: the fast path acts on recalled experiences, so it "
                    "needs a memory, memory_size > 0 and shots > 0"
                )
            return self
        extra = [
            f
            for f in (
                "llm",
                "memory",
                "memory_size",
                "memory_kinds",
                "memory_extra",
                "sticky_margin",
            )
            if getattr(self, f) is not None
        ]
        extra += [f for f in ("fast_path", "safety") if getattr(self, f) is not False]
        if self.max_llm_failures != 3:
            extra.append("max_llm_failures")
        if extra:
            raise ValueError(
                f"agent {self.name!r} of kind {self.kind!r} takes no {', '.join(extra)}; "
                "those are for kind 'dilu'"
            )
        if self.kind == "rl" and not self.model_path:
            raise ValueError(
                f"agent {self.name!r}: an rl agent needs model_path, the .zip that "
                "scripts/train_rl.py saved"
            )
        if self.kind != "rl" and self.model_path is not None:
            raise ValueError(f"agent {self.name!r}: model_path is for rl agents only")
        return self

    @property
    def zero_shot(self) -> bool:
        """Whether the agent drives without recalled experiences."""
        return self.memory is None or self.memory_size == 0 or self.shots == 0

    def llm_spec(self) -> EmbeddedLLMSpec | OpenAILLMSpec | ScriptedLLMSpec:
        """The DiLu agent's model spec (embedded when none is given)."""
        return self.llm if self.llm is not None else EmbeddedLLMSpec()

    def info(self) -> AgentInfo:
        """What reports and plots know about this agent."""
        model: str | None = None
        memory_size: int | None = None
        shots: int | None = None
        if self.kind == "dilu":
            model = self.llm_spec().label()
            memory_size = 0 if self.zero_shot else self.memory_size
            if memory_size and self.memory_extra:
                memory_size += sum(n for _, n in self.memory_extra)
            shots = 0 if self.zero_shot else self.shots
        elif self.kind == "rl":
            model = Path(self.model_path or "").name
        return AgentInfo(
            name=self.name,
            kind=self.kind,
            model=model,
            memory_size=memory_size,
            shots=shots,
            fingerprint=self.fingerprint(),
        )

    def fingerprint(self, *, named: bool = True) -> str:
        """A short hash of the agent's full specification.

        Args:
            named: with ``False`` the name is left out: two specs with equal unnamed
                fingerprints build the same agent under different names (how
                ``dilu eval --reuse-from`` finds episodes it can copy).
        """
        data = self._identity()
        if not named:
            del data["name"]
        return fingerprint(data)

    def _identity(self) -> dict[str, Any]:
        # Options left off are left out, so specs written before they existed keep
        # their fingerprints (and a rerun into an old output directory still resumes).
        data = self.model_dump(mode="json", exclude={"max_llm_failures"})
        for option in ("fast_path", "safety"):
            if data[option] is False:
                del data[option]
        if data["description"] == "full":
            del data["description"]
        if data["sticky_margin"] is None:
            del data["sticky_margin"]
        if data["memory_extra"] is None:
            del data["memory_extra"]
        if data["shot_order"] == "stable":
            del data["shot_order"]
        # Off, as agents recorded before lessons were shown; and moot without recall.
        if data["lessons"] is False or self.kind != "dilu" or self.zero_shot:
            del data["lessons"]
        llm = data.get("llm")
        if isinstance(llm, dict):
            for option in ("prompt_cache_mib", "flash_attn", "lora"):
                if option in llm and llm[option] is None:
                    del llm[option]
            if llm.get("shared") is False:
                del llm["shared"]
            for option, default in (("max_retries", 3), ("choice_mode", "none")):
                if llm.get("kind") == "openai" and llm.get(option) == default:
                    del llm[option]
        return data

    def check(self) -> None:
        """Fail now, with a clear message, on what would make building every episode's agent fail.

        Raises:
            ConfigError: a memory directory or model file does not exist.
        """
        if self.kind == "rl" and self.model_path and not Path(self.model_path).is_file():
            raise ConfigError(
                f"agent {self.name!r}: RL model file {self.model_path} does not exist; "
                "train one with: python scripts/train_rl.py"
            )
        if self.kind == "dilu" and not self.zero_shot and self.memory != SEED_MEMORY:
            if not Path(str(self.memory)).is_dir():
                raise ConfigError(
                    f"agent {self.name!r}: memory directory {self.memory} does not exist; "
                    "create one with 'dilu learn' or 'dilu memory init', or use memory = 'seed'"
                )

    def driver(self) -> DriverSpec:
        """The DiLu agent's driver spec (kind ``dilu`` only): what `dilu.build` builds.

        Raises:
            ConfigError: the agent is not of kind ``dilu``.
        """
        if self.kind != "dilu":
            raise ConfigError(f"agent {self.name!r} is a {self.kind} agent, not a DiLu driver")
        memory = None
        if not self.zero_shot:
            memory = MemorySpec(
                source=str(self.memory),
                size=self.memory_size,
                kinds=self.memory_kinds,
                extra=self.memory_extra,
            )
        fast_path = FastPath() if self.fast_path is True else (self.fast_path or None)
        return DriverSpec(
            name=self.name,
            llm=self.llm_spec(),
            memory=memory,
            few_shot=0 if memory is None else self.shots,
            prompt=PromptStyle(
                description=self.description,
                risk_facts=self.risk_facts,
                intention=self.intention,
                shot_order=self.shot_order,
                lessons=self.lessons,
            ),
            fast_path=fast_path,
            safety=GuardSpec(strict=self.safety == "strict") if self.safety else None,
            sticky_margin=self.sticky_margin,
            max_llm_failures=self.max_llm_failures or None,
        )


class RunnerSpec(_Spec):
    """Where episodes run.

    Attributes:
        kind: ``sequential``, ``thread`` (concurrent episodes in one process: LLM
            calls overlap), ``process`` (a local process pool) or ``ray``.
        workers: concurrent episodes (processes, for the process runner).
        threads: concurrent episodes per process (process runner only).
        start_method: how the process runner starts processes: ``spawn`` (clean,
            seconds each), ``fork`` (milliseconds; only when nothing else runs
            threads in this process) or ``forkserver``.
        address: the Ray cluster to run on (ray only), e.g. ``"127.0.0.1:6379"``;
            ``None`` uses ``RAY_ADDRESS`` if set, else starts a local cluster.
    """

    kind: RunnerKind = "process"
    workers: int = Field(2, ge=1)
    threads: int = Field(1, ge=1)
    start_method: Literal["spawn", "fork", "forkserver"] = "spawn"
    address: str | None = None


class VideoSpec(_Spec):
    """Which episodes get a video; a field left out matches everything.

    Attributes:
        agents: agent names.
        settings: setting names.
        seeds: seeds.
    """

    agents: list[str] | None = None
    settings: list[str] | None = None
    seeds: list[int] | None = None

    def wants(self, agent: str, setting: str, seed: int) -> bool:
        """Whether the episode (agent, setting, seed) gets a video."""
        return (
            (self.agents is None or agent in self.agents)
            and (self.settings is None or setting in self.settings)
            and (self.seeds is None or seed in self.seeds)
        )


class ExperimentConfig(_Spec):
    """An evaluation experiment, as ``dilu eval`` reads it from TOML or JSON.

    In ``agents``, a ``memory_size`` or ``shots`` given as a list expands into one
    agent per combination, named ``<name>-mem<size>-<shots>shot`` (a size of 0 gives
    a single zero-shot agent, ``<name>-mem0``). Relative paths are relative to the
    current directory.

    Attributes:
        name: the experiment's name.
        description: what it measures.
        settings: setting names (any ``lane-L-density-D``) or full setting tables.
        seeds: one episode per seed per setting per agent; ``"protocol"`` is the 17
            protocol seeds (the default).
        env_id: run every setting on this highway-env id instead of its own.
        max_steps: stop episodes after this many decisions (then none completes
            unless the setting's duration is at most this).
        agents: the agents under test.
        baselines: the baselines added before them (default: all three).
        rl_model: the RL baseline's model file; without it the RL baseline is
            left out and the report says so.
        allow_scripted: accept scripted models (CI and tests only).
        detail: how much of each episode the records keep.
        runner: where the episodes run.
        videos: which episodes get a video, if any.
        plots: whether to draw the plots.
        comparisons: pairs of agent names (baselines included) to test against each
            other on the same seeds: ``report.md`` then ends with McNemar's exact test on
            success and the Wilcoxon signed-rank test on success steps for each pair on
            each setting (`dilu.eval.paired`).
    """

    name: str = Field(min_length=1)
    description: str = ""
    settings: list[str | HighwaySetting] = Field(default_factory=lambda: _all_settings())
    seeds: list[int] = Field(default_factory=lambda: list(PROTOCOL_SEEDS))
    env_id: EnvId | None = None
    max_steps: int | None = Field(None, ge=1)
    agents: list[AgentSpec] = Field(default_factory=list)
    baselines: list[BaselineKind] = Field(default_factory=lambda: _all_baselines())
    rl_model: str = DEFAULT_RL_MODEL
    allow_scripted: bool = False
    detail: Detail = "compact"
    runner: RunnerSpec = Field(default_factory=RunnerSpec)
    videos: VideoSpec | None = None
    plots: bool = True
    comparisons: list[tuple[str, str]] = Field(default_factory=list)

    @model_validator(mode="before")
    @classmethod
    def _expand(cls, data: Any) -> Any:
        if not isinstance(data, Mapping):
            return data
        data = dict(data)
        if data.get("seeds") == "protocol":
            data["seeds"] = list(PROTOCOL_SEEDS)
        agents = data.get("agents")
        if isinstance(agents, list):
            data["agents"] = [a for raw in agents for a in _expand_agent(raw)]
        return data

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, seeds: list[int]) -> list[int]:
        if not seeds:
            raise ValueError("seeds is empty; give at least one seed or 'protocol'")
        if len(set(seeds)) != len(seeds):
            raise ValueError("seeds repeat; every seed is one episode, list each once")
        if any(s < 0 for s in seeds):
            raise ValueError("seeds must be non-negative integers")
        return seeds

    @field_validator("settings")
    @classmethod
    def _settings(cls, settings: list[str | HighwaySetting]) -> list[str | HighwaySetting]:
        if not settings:
            raise ValueError("settings is empty; name at least one, e.g. 'lane-4-density-2'")
        for s in settings:
            if isinstance(s, str):
                resolve_setting(s)
        return settings

    @model_validator(mode="after")
    def _check(self) -> ExperimentConfig:
        names = [a.name for a in self.agents] + [
            _BASELINE_NAMES[b] for b in dict.fromkeys(self.baselines)
        ]
        repeated = sorted({n for n in names if names.count(n) > 1})
        if repeated:
            raise ValueError(f"agent names repeat: {repeated}; every agent needs its own name")
        scripted = [a.name for a in self.agents if a.llm is not None and a.llm.kind == "scripted"]
        if scripted and not self.allow_scripted:
            raise ValueError(
                f"agents {scripted} use a scripted model, which measures nothing; it is for "
                "CI and tests: set allow_scripted = true to run it anyway"
            )
        setting_names = [s if isinstance(s, str) else s.name for s in self.settings]
        if len(set(setting_names)) != len(setting_names):
            raise ValueError("settings repeat; list each setting once")
        if not self.agents and not self.baselines:
            raise ValueError("no agents and no baselines: nothing to evaluate")
        unknown = sorted({n for pair in self.comparisons for n in pair} - set(names))
        if unknown:
            raise ValueError(
                f"comparisons name agents {unknown} that the experiment does not have; "
                f"its agents are {names}"
            )
        same = [a for a, b in self.comparisons if a == b]
        if same:
            raise ValueError(f"comparisons pair {same} with itself; name two different agents")
        return self

    def resolved_settings(self) -> list[HighwaySetting]:
        """The settings, on ``env_id`` when it is set."""
        out = [resolve_setting(s) for s in self.settings]
        return [s.with_env(self.env_id) for s in out] if self.env_id else out

    def agent_specs(self) -> tuple[list[AgentSpec], list[str]]:
        """The baselines, then the agents; and notes on any baseline left out."""
        baselines, notes = baseline_specs(self.baselines, self.rl_model)
        return [*baselines, *self.agents], notes


def _all_settings() -> list[str | HighwaySetting]:
    return list(SETTINGS)


def _all_baselines() -> list[BaselineKind]:
    return ["idle", "teacher", "rl"]


def baseline_specs(
    kinds: Iterable[BaselineKind] = ("idle", "teacher", "rl"),
    rl_model: str | os.PathLike[str] = DEFAULT_RL_MODEL,
) -> tuple[list[AgentSpec], list[str]]:
    """The baseline agents every report includes, and notes on those left out.

    The RL baseline appears only when ``rl_model`` exists; otherwise a note says so.

    Args:
        kinds: which baselines.
        rl_model: the RL baseline's saved model.
    """
    specs: list[AgentSpec] = []
    notes: list[str] = []
    for kind in dict.fromkeys(kinds):
        name = _BASELINE_NAMES[kind]
        if kind == "rl":
            if not Path(rl_model).is_file():
                notes.append(
                    f"The RL baseline is left out: no trained model at {rl_model} "
                    "(train one with: python scripts/train_rl.py)."
                )
                continue
            specs.append(AgentSpec(name=name, kind="rl", model_path=str(rl_model)))
        else:
            specs.append(AgentSpec(name=name, kind=kind))
    return specs, notes


def _expand_agent(raw: Any) -> list[Any]:
    if not isinstance(raw, Mapping):
        return [raw]
    sizes = raw.get("memory_size")
    shots = raw.get("shots")
    if not isinstance(sizes, list) and not isinstance(shots, list):
        return [raw]
    size_list = sizes if isinstance(sizes, list) else [sizes]
    shot_list = shots if isinstance(shots, list) else [shots]
    base = str(raw.get("name", "dilu"))
    out: list[Any] = []
    seen: set[str] = set()
    for size, k in product(size_list, shot_list):
        if size == 0:
            name, k = f"{base}-mem0", 0
        else:
            name = f"{base}-mem{'all' if size is None else size}-{k}shot"
        if name in seen:
            continue
        seen.add(name)
        agent = {**raw, "name": name, "memory_size": size}
        if k is None:
            agent.pop("shots", None)
        else:
            agent["shots"] = k
        out.append(agent)
    return out


def load_config(path: str | os.PathLike[str]) -> ExperimentConfig:
    """Read an experiment config from a ``.toml`` or ``.json`` file.

    Raises:
        ConfigError: the file is missing, is a folder, is unreadable or does not
            describe a valid experiment; the message points at the offending field.
    """
    p = Path(path)
    if p.is_dir():
        saved = [p / n for n in ("config.toml", "config.json") if (p / n).is_file()]
        if saved:
            raise ConfigError(
                f"{p} is a folder, not a config file; it holds the config of the results "
                f"there, so to resume or report them run: dilu eval {saved[0]} --out {p}"
            )
        raise ConfigError(
            f"{p} is a folder, not a config file; pass a .toml or .json experiment config "
            "(see configs/ for examples)"
        )
    if not p.is_file():
        raise ConfigError(f"experiment config {p} does not exist; see configs/ for examples")
    data = _read_mapping(p)
    return parse_config(data, source=str(p))


def parse_config(data: Mapping[str, Any], *, source: str = "config") -> ExperimentConfig:
    """Validate experiment config data (as read from TOML or JSON).

    Raises:
        ConfigError: the data does not describe a valid experiment.
    """
    try:
        return ExperimentConfig.model_validate(dict(data))
    except ValidationError as exc:
        raise ConfigError(f"{source} is not a valid experiment config:\n{_explain(exc)}") from exc
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from exc


def _read_mapping(p: Path) -> dict[str, Any]:
    suffix = p.suffix.lower()
    try:
        if suffix == ".toml":
            if sys.version_info >= (3, 11):
                import tomllib
            else:  # pragma: no cover - Python 3.10
                import tomli as tomllib
            with open(p, "rb") as f:
                return dict(tomllib.load(f))
        if suffix == ".json":
            loaded = json.loads(p.read_text(encoding="utf-8"))
            if not isinstance(loaded, dict):
                raise ConfigError(f"{p} must hold a JSON object at the top level")
            return loaded
    except (OSError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"could not read experiment config {p}: {exc}") from exc
    raise ConfigError(f"experiment config {p} must be a .toml or .json file")


def _explain(exc: ValidationError) -> str:
    lines = []
    for err in exc.errors():
        where = ".".join(str(part) for part in err["loc"]) or "(top level)"
        lines.append(f"  {where}: {err['msg']}")
    return "\n".join(lines)
