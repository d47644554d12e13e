"""Memory from trajectories against memory from simulation (the paper's figure 6b, reduced).

Builds two memories of the same size with the same explainer (the rule-based teacher)
and the same action-balanced selection; only where the scenes come from differs:

- trajectory: decisions of recorded drivers, imported with `dilu.trajectories` from the
  synthetic highD-style recording (no real dataset is available offline);
- simulation: decisions the teacher took in highway-env ``lane-4-density-2`` on training
  seeds that are not protocol seeds.

Then a driver uses each memory on ``lane-4-density-2`` and ``lane-5-density-3``, next to
the always-IDLE and teacher baselines, and the report is written as markdown:

- ``--driver llm`` (the paper's): the DiLu agent with the embedded LLM, 3-shot;
- ``--driver recall``: no LLM; each decision takes the action the recalled experiences
  vote for (similarity-weighted, among the available ones). It measures what the memory
  itself holds, at simulator speed, where the LLM run does not fit the machine.

Evaluation is resumable: rerun the same command to continue.

Usage:
    PYTHONPATH=src python -m benchmarks.trajectory_memory --driver recall
    PYTHONPATH=src python -m benchmarks.trajectory_memory --driver llm --seeds 4
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

from dilu.config import PROTOCOL_SEEDS, resolve_setting
from dilu.describe.highway import HighwayDescriptor
from dilu.episode import run_episode
from dilu.eval import AgentSpec, EmbeddedLLMSpec, EpisodeRecord, evaluate, memory_subset
from dilu.eval.baselines import idle_agent, teacher_agent
from dilu.eval.protocol import Agents
from dilu.memory.base import MemoryStore
from dilu.memory.faiss_store import FaissMemoryStore
from dilu.policy import Policy
from dilu.teacher import TeacherDriver
from dilu.trajectories import (
    ImportOptions,
    TeacherExplainer,
    TrajectoryImporter,
    balanced_sample,
    find_recordings,
    import_trajectories,
)
from dilu.trajectories.synthetic import write_synthetic_recording
from dilu.types import (
    Action,
    Decision,
    DecisionPath,
    DecodeStatus,
    Experience,
    ExperienceKind,
    Provenance,
    Scene,
)

SETTINGS = ("lane-4-density-2", "lane-5-density-3")
TRAINING_SEEDS = (1, 2, 3, 4)
assert not set(TRAINING_SEEDS) & set(PROTOCOL_SEEDS)


def trajectory_memory(out: Path, size: int) -> Path:
    """Import ``size`` experiences from the synthetic recording."""
    folder = out / "memory-trajectory"
    if (folder / "MANIFEST.json").exists():
        return folder
    data = out / "synthetic-recording"
    write_synthetic_recording(data)
    store = FaissMemoryStore(path=folder)
    importer = TrajectoryImporter(ImportOptions(dataset="synthetic-highD", limit=size))
    report = import_trajectories(find_recordings(data), store, importer)
    store.save()
    print(f"trajectory memory: {len(store)} experiences, actions {dict(report.experiences)}")
    return folder


def simulation_memory(out: Path, size: int) -> Path:
    """Collect the teacher's decisions in simulation and keep ``size`` of them, balanced."""
    from dilu.envs.highway import HighwayEnvironment

    folder = out / "memory-simulation"
    if (folder / "MANIFEST.json").exists():
        return folder
    setting = resolve_setting("lane-4-density-2")
    teacher = TeacherDriver()
    candidates: list[tuple[int, int, Scene]] = []
    actions = {}
    with HighwayEnvironment(setting) as env:
        for seed in TRAINING_SEEDS:
            episode = run_episode(teacher, env, seed)
            for step in episode.steps:
                if not step.crashed:
                    candidates.append((seed, step.step, step.scene))
                    actions[(seed, step.step)] = step.decision.action
    chosen = balanced_sample(candidates, lambda c: actions[(c[0], c[1])], size)
    descriptor = HighwayDescriptor()
    explainer = TeacherExplainer(teacher)
    experiences = []
    for seed, index, scene in chosen:
        action = actions[(seed, index)]
        scenario = descriptor.describe(scene)
        experiences.append(
            Experience(
                key=scenario.key,
                scenario=scenario.description,
                actions=scenario.actions,
                reasoning=explainer.explain(scene, scenario, action).text,
                action=action,
                kind=ExperienceKind.SEED,
                scene=scene,
                provenance=Provenance(
                    source="teacher",
                    seed=seed,
                    frame=index,
                    setting=setting.name,
                    model="teacher",
                ),
            )
        )
    store = FaissMemoryStore(path=folder)
    store.add(experiences)
    store.save()
    counts: dict[str, int] = {}
    for e in experiences:
        counts[e.action.name] = counts.get(e.action.name, 0) + 1
    print(f"simulation memory: {len(store)} experiences from {len(candidates)}, actions {counts}")
    return folder


class RecallPolicy(Policy):
    """Takes the action the ``k`` most similar experiences vote for, weighted by similarity."""

    def __init__(self, memory: MemoryStore, k: int, name: str) -> None:
        self.memory = memory
        self.k = k
        self.name = name
        self.descriptor = HighwayDescriptor()

    def decide(self, scene: Scene) -> Decision:
        started = time.perf_counter()
        key = self.descriptor.describe(scene).key
        recalled = self.memory.search(key, self.k, scene=scene)
        votes: dict[Action, float] = {}
        for r in recalled:
            if r.experience.action in scene.available_actions:
                votes[r.experience.action] = votes.get(r.experience.action, 0.0) + r.score
        # Ties go to the action of the most similar experience (dicts keep insertion order).
        action = max(votes, key=lambda a: votes[a]) if votes else Action.IDLE
        return Decision(
            action=action,
            status=DecodeStatus.PARSED,
            path=DecisionPath.MEMORY,
            recalled_ids=[r.experience.id for r in recalled],
            recalled_scores=[r.score for r in recalled],
            latency_s=time.perf_counter() - started,
        )


class RecallFactory:
    """Builds a fresh `RecallPolicy` over the first ``size`` experiences of a store."""

    def __init__(self, memory: Path, size: int, k: int, name: str) -> None:
        self.memory, self.size, self.k, self.name = memory, size, k, name

    def __call__(self) -> Policy:
        return RecallPolicy(memory_subset(str(self.memory), self.size), self.k, self.name)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/trajectory-memory", help="output folder")
    parser.add_argument(
        "--driver", choices=["llm", "recall"], default="llm", help="who drives with the memory"
    )
    parser.add_argument("--size", type=int, default=20, help="experiences per memory")
    parser.add_argument("--shots", type=int, default=3, help="experiences recalled per decision")
    parser.add_argument(
        "--seeds",
        type=int,
        default=len(PROTOCOL_SEEDS),
        help="use the first N protocol seeds (default all 17)",
    )
    parser.add_argument("--threads", type=int, default=None, help="LLM CPU threads")
    parser.add_argument("--build-only", action="store_true", help="build the memories and stop")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    memories = {
        "trajectory": trajectory_memory(out, args.size),
        "simulation": simulation_memory(out, args.size),
    }
    if args.build_only:
        return 0
    if args.driver == "llm":
        llm = EmbeddedLLMSpec(n_threads=args.threads)
        specs = [
            AgentSpec(name="always-idle", kind="idle"),
            AgentSpec(name="teacher", kind="teacher"),
        ]
        specs += [
            AgentSpec(
                name=f"{source}-{args.size}",
                kind="dilu",
                llm=llm,
                memory=str(path),
                memory_size=args.size,
                shots=args.shots,
            )
            for source, path in memories.items()
        ]
        agents: Agents = specs
    else:
        factories: dict[str, Callable[[], Policy]] = {
            "always-idle": idle_agent,
            "teacher": teacher_agent,
        }
        for source, path in memories.items():
            name = f"{source}-{args.size}-recall{args.shots}"
            factories[name] = RecallFactory(path, args.size, args.shots, name)
        agents = factories
    seeds = PROTOCOL_SEEDS[: args.seeds]
    started = time.perf_counter()

    def progress(record: EpisodeRecord) -> None:
        print(
            f"[{time.perf_counter() - started:7.0f} s] {record.agent.name} {record.setting} "
            f"seed {record.seed}: {record.outcome.value}, {record.success_steps} steps",
            flush=True,
        )

    notes = [
        "Trajectory memory: the synthetic highD-style recording "
        "(scripts/make_synthetic_tracks.py), not a real dataset.",
        f"Seeds: the first {len(seeds)} of the 17 protocol seeds ({', '.join(map(str, seeds))}).",
        f"Both memories: {args.size} experiences, teacher reasoning, action-balanced; "
        f"{args.shots} recalled per decision with the default scene embedder.",
        "Driver: "
        + (
            "the DiLu agent with the embedded LLM."
            if args.driver == "llm"
            else "memory recall only (similarity-weighted vote of the recalled actions), no LLM."
        ),
    ]
    report = evaluate(
        agents,
        SETTINGS,
        seeds,
        output=out / f"eval-{args.driver}",
        progress=progress,
        notes=notes,
    )
    table = report.to_markdown()
    (out / f"summary-{args.driver}.md").write_text(table, encoding="utf-8")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
