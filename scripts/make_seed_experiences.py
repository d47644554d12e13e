"""Regenerate src/dilu/memory/seed/seed_experiences.jsonl from the simulator.

Each seed experience is a real lane-4-density-2 scene (highway-v0, non-protocol seed),
reached by replaying a fixed action prefix, with reasoning written by hand for that
scene. The script checks that the simulator still produces the scene the reasoning
talks about (by its key) and refuses to write otherwise.

    PYTHONPATH=src .venv/bin/python scripts/make_seed_experiences.py          # write
    PYTHONPATH=src .venv/bin/python scripts/make_seed_experiences.py --show   # inspect
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib.metadata import version
from pathlib import Path

from dilu.config import PROTOCOL_SEEDS
from dilu.describe import HighwayDescriptor
from dilu.envs.highway import HighwayEnvironment
from dilu.memory.exchange import export_experiences
from dilu.types import Action, Experience, ExperienceKind, Provenance

SETTING = "lane-4-density-2"
OUT = Path(__file__).resolve().parents[1] / "src/dilu/memory/seed/seed_experiences.jsonl"
WRITTEN = datetime(2025, 1, 1, tzinfo=timezone.utc)
A = Action


@dataclass(frozen=True)
class Recipe:
    name: str
    seed: int
    prefix: tuple[Action, ...]
    action: Action
    key: str
    reasoning: str


RECIPES = (
    Recipe(
        name="keep-speed",
        seed=1008,
        prefix=(A.LANE_RIGHT, A.IDLE),
        action=A.IDLE,
        key="lanes 4 | ego lane 3 of 4 speed 25.2 acc 0.0 | ahead 74 m speed 20.8 acc -0.4 | "
        "behind none | left ahead 34 m speed 11.8 acc -1.3 | left behind 6 m speed 13.9 acc 0.4 "
        "moving right | right ahead 13 m speed 11.5 acc -1.9 | right behind none",
        reasoning="""\
Vehicle 8 is 74 m ahead in my lane at 20.8 m/s; at my 25.2 m/s the gap lasts about 15 s, so I \
need not brake or speed up. Left: vehicle 5 is 34 m ahead at 11.8 m/s and braking, and \
vehicle 1 is 6 m behind me: unsafe. Right: vehicle 3 is 13 m ahead at 11.5 m/s: unsafe. I \
keep my lane and speed.
Final decision: 1""",
    ),
    Recipe(
        name="accelerate",
        seed=1005,
        prefix=(),
        action=A.FASTER,
        key="lanes 4 | ego lane 2 of 4 speed 25.0 acc 0.0 | ahead none | behind none | left "
        "ahead 11 m speed 21.9 acc 0.0 | left behind none | right ahead 42 m speed 22.5 acc 0.0 "
        "| right behind none",
        reasoning="""\
My lane is empty for 100 m ahead and nobody is behind me. At 25.0 m/s, level 7 of 9, I can go \
faster. Vehicle 1, 11 m ahead on my left at 21.9 m/s, and vehicle 4, 42 m ahead on my right \
at 22.5 m/s, are in their own lanes, not in my way. Speeding up in my empty lane is safe.
Final decision: 3""",
    ),
    Recipe(
        name="slow-down",
        seed=1004,
        prefix=(A.FASTER, A.SLOWER, A.LANE_LEFT, A.SLOWER),
        action=A.SLOWER,
        key="lanes 4 | ego lane 2 of 4 speed 22.5 acc -1.1 | ahead 12 m speed 17.6 acc 0.2 | "
        "behind none | left ahead 33 m speed 18.4 acc -0.8 | left behind 15 m speed 18.2 acc "
        "-0.3 | right ahead 29 m speed 7.7 acc 0.6 | right behind none",
        reasoning="""\
Vehicle 4 is 12 m ahead in my lane at 17.6 m/s; I drive 22.5 m/s and close in at 5 m/s, so \
the gap is gone in under 1.5 s: keeping my speed or accelerating would hit it. Left, vehicle \
5 ahead drives 18.4 m/s, no faster; right, vehicle 8 ahead drives 7.7 m/s, worse. I slow \
down.
Final decision: 4""",
    ),
    Recipe(
        name="change-right",
        seed=1007,
        prefix=(),
        action=A.LANE_RIGHT,
        key="lanes 4 | ego lane 1 of 4 speed 25.0 acc 0.0 | ahead 10 m speed 22.9 acc 0.0 | "
        "behind none | left ahead no lane | left behind no lane | right ahead 74 m speed 22.2 "
        "acc 0.0 | right behind none",
        reasoning="""\
I am in the leftmost lane. Vehicle 1 is 10 m ahead at 22.9 m/s; at my 25.0 m/s I reach it in \
under 3 s, so keeping my speed or accelerating is unsafe. The right lane is clear: vehicle 7 \
is 74 m ahead there and nobody is behind me. Moving right clears my path without braking.
Final decision: 2""",
    ),
    Recipe(
        name="change-left",
        seed=1014,
        prefix=(A.SLOWER, A.SLOWER, A.IDLE, A.SLOWER, A.IDLE, A.IDLE, A.SLOWER, A.IDLE, A.IDLE),
        action=A.LANE_LEFT,
        key="lanes 4 | ego lane 3 of 4 speed 11.8 acc 0.0 | ahead 43 m speed 10.8 acc -0.4 | "
        "behind none | left ahead 23 m speed 17.0 acc 0.3 | left behind none | right ahead 29 m "
        "speed 14.6 acc -0.4 | right behind none",
        reasoning="""\
Vehicle 4 is 43 m ahead in my lane at 10.8 m/s, so I crawl at 11.8 m/s. Left: vehicle 1 is 23 \
m ahead at 17.0 m/s, pulling away, and nobody is behind me there, so moving over is safe. \
Right: vehicle 2 drives only 14.6 m/s. I change to the faster left lane.
Final decision: 0""",
    ),
)


def build(show: bool) -> list[Experience]:
    env = HighwayEnvironment(SETTING)
    descriptor = HighwayDescriptor()
    out: list[Experience] = []
    try:
        for r in RECIPES:
            assert r.seed not in PROTOCOL_SEEDS, f"{r.name}: seed {r.seed} is a protocol seed"
            scene = env.reset(seed=r.seed)
            for action in r.prefix:
                scene = env.step(action).scene
            text = descriptor.describe(scene)
            if show:
                print(f"===== {r.name} (seed {r.seed}, step {len(r.prefix)})")
                print(HighwayDescriptor(risk_facts=True).describe(scene).description)
                print(text.key)
            if text.key != r.key:
                sys.exit(
                    f"{r.name}: the simulator now gives another scene than the reasoning "
                    f"describes.\n  expected: {r.key}\n  got:      {text.key}\n"
                    "Rewrite this recipe's reasoning for the new scene."
                )
            if r.action not in scene.available_actions:
                sys.exit(f"{r.name}: {r.action.name} is not available in the scene")
            last = r.reasoning.strip().splitlines()[-1]
            assert last == f"Final decision: {r.action.value}", f"{r.name}: bad final line"
            out.append(
                Experience(
                    id=f"seed-{r.name}",
                    key=text.key,
                    scenario=text.description,
                    actions=text.actions,
                    reasoning=r.reasoning,
                    action=r.action,
                    kind=ExperienceKind.SEED,
                    scene=scene,
                    provenance=Provenance(
                        source="seed",
                        created_at=WRITTEN,
                        seed=r.seed,
                        frame=len(r.prefix),
                        setting=SETTING,
                        note="hand-written instructor reasoning",
                    ),
                )
            )
    finally:
        env.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--show", action="store_true", help="print the scenes, write nothing")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    experiences = build(args.show)
    if args.show:
        return
    source = {
        "script": "scripts/make_seed_experiences.py",
        "setting": SETTING,
        "env_id": "highway-v0",
        "highway_env": version("highway-env"),
    }
    n = export_experiences(experiences, args.out, source=source)
    print(f"wrote {n} seed experiences to {args.out}")


if __name__ == "__main__":
    main()
