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
Let me check each direction. In my lane, vehicle 8 is 74 m ahead at 20.8 m/s; I drive 25.2 m/s, \
so I close in at about 4.4 m/s and the gap of roughly 69 m lasts about 15 s. No need to brake \
yet, and no reason to speed up. To my left, vehicle 5 is 34 m ahead at only 11.8 m/s and \
braking, and vehicle 1 is right beside me: changing left is dangerous. To my right, vehicle 3 \
is 13 m ahead at 11.5 m/s; moving there would put me on its bumper. The safe choice is to stay \
in my lane at my current speed and keep watching the gap ahead.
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
My lane is empty for 100 m ahead and nobody is behind me, so nothing limits my speed here. I \
drive 25.0 m/s at target level 7 of 9, below the fastest level. To my left, vehicle 1 is 11 m \
ahead at 21.9 m/s; it is in another lane, so it does not block me, and I should not move over \
towards it. To my right, vehicle 4 is 42 m ahead at 22.5 m/s, also out of my way. Speeding up \
in my own empty lane is safe and makes progress; a lane change would gain nothing.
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
Vehicle 4 is only 12 m ahead in my lane, about 7 m bumper to bumper, at 17.6 m/s while I drive \
22.5 m/s. I close in at about 5 m/s, so the gap is gone in under 1.5 s: I must slow down now. \
Would a lane change help? The left lane is no faster: vehicle 5 ahead there drives 18.4 m/s, \
so I would have to brake anyway, and the manoeuvre takes time I do not have. To my right, \
vehicle 8 is 29 m ahead at only 7.7 m/s, which is worse. Keeping my speed or accelerating \
would hit vehicle 4. Decelerating is the safe choice.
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
I am in the leftmost lane, so I cannot move left. Vehicle 1 is 10 m ahead of me, only about \
5 m bumper to bumper, at 22.9 m/s while I drive 25.0 m/s; I close in at 2 m/s and would reach \
it in under 3 s, so keeping my speed or accelerating is unsafe. The lane to my right is clear: \
vehicle 7 is 74 m ahead there at 22.2 m/s, and nobody is behind me in that lane, so moving \
over cuts no one off. Changing to the right lane removes the car from my path without \
braking, and there is plenty of room.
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
In my lane, vehicle 4 is 43 m ahead at 10.8 m/s; I drive 11.8 m/s, so I slowly close in and am \
stuck at a crawl behind it. The lane to my left flows faster: vehicle 1 is 23 m ahead there at \
17.0 m/s, pulling away from me, and no vehicle is behind me in that lane, so I can move over \
without cutting anyone off. The right lane is clear behind too, but its car, vehicle 2, 29 m \
ahead, drives only 14.6 m/s. The left lane is safe and lets me regain speed, so I change to \
the left.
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
