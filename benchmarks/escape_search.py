"""Which episodes no driver can survive: an exhaustive search over the first decisions.

For each setting and seed, every sequence of available meta-actions is tried for the
first ``--depth`` decisions (depth first, the teacher's choice first at every node,
highway-env's state copied at each branch), pruning a branch when the ego crashes. An
episode where every branch crashes is lost whatever the driver does: its decisions only
decide how late. One branch that survives ``--depth`` decisions is enough to call the
start escapable (it may still be lost later).

This changes no driver and tunes nothing; run on the protocol's seeds it bounds the
success rate any agent can reach there.

Prints, per setting and seed, ``unavoidable (every branch crashed within k decisions)`` or
``escapable``, with the number of decisions simulated, then the bound per setting.

Run (seconds per escapable seed, up to minutes for an unavoidable one):
    PYTHONPATH=src python -m benchmarks.escape_search --seeds protocol --depth 5
"""

from __future__ import annotations

import argparse
import copy

from benchmarks.teacher_success import parse_seeds
from dilu.config import SETTINGS
from dilu.envs.highway import HighwayEnvironment
from dilu.teacher import TeacherDriver
from dilu.types import Action, Scene


class Search:
    def __init__(self, depth: int, teacher: TeacherDriver) -> None:
        self.depth = depth
        self.teacher = teacher
        self.steps = 0
        self.reached = 0  # the most decisions any branch survived

    def survives(self, env: HighwayEnvironment, scene: Scene, made: int) -> bool:
        """Whether some continuation from ``scene`` survives to ``depth`` decisions."""
        if made >= self.depth:
            return True
        first = self.teacher.decide(scene).action
        order = [first, *(a for a in scene.available_actions if a != first)]
        for i, action in enumerate(order):
            branch = env if i == len(order) - 1 else copy.deepcopy(env)
            outcome = branch.step(Action(action))
            self.steps += 1
            if outcome.crashed:
                continue
            self.reached = max(self.reached, made + 1)
            if outcome.done or self.survives(branch, outcome.scene, made + 1):
                return True
        return False


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS))
    ap.add_argument("--seeds", default="protocol", help="protocol, 0-59 or 1,2,3")
    ap.add_argument("--depth", type=int, default=5, help="decisions a branch must survive")
    args = ap.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    teacher = TeacherDriver()
    bounds = []
    for setting in args.settings:
        env = HighwayEnvironment(setting)
        lost = 0
        for seed in seeds:
            scene = env.reset(seed)
            search = Search(args.depth, teacher)
            if search.survives(copy.deepcopy(env), scene, 0):
                verdict = "escapable"
            else:
                lost += 1
                verdict = (
                    f"unavoidable (every branch crashed within {search.reached + 1} decisions)"
                )
            print(
                f"{setting} seed {seed}: {verdict}, {search.steps} decisions simulated", flush=True
            )
        env.close()
        kept = len(seeds) - lost
        bounds.append(
            f"| {setting} | {lost} | {kept}/{len(seeds)} ({100 * kept / len(seeds):.0f} %) |"
        )
    print()
    print(
        f"| setting | episodes lost whatever the driver does (depth {args.depth}) "
        "| best possible SR |"
    )
    print("|---|---|---|")
    print("\n".join(bounds))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
