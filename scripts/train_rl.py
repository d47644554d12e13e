"""Train the RL baseline: a DQN on lane-4-density-2, seeing the same scenes as every driver.

The default budget is 20 000 decisions on highway-fast-v0 with the fast variant's light
traffic (20 vehicles, 5 Hz simulation), which takes roughly 15-30 minutes on two cores;
the paper's GRAD baseline trained for 600 000 episodes, so expect a much weaker policy.
Training never uses the protocol seeds. The model lands where the shipped configs look
for it (.models/rl/dqn-lane-4-density-2.zip, with a .json description beside it).

    pip install 'dilu[rl]'
    PYTHONPATH=src python scripts/train_rl.py [--timesteps 20000] [--out PATH]
"""

from __future__ import annotations

import argparse
import time

from dilu.config import resolve_setting
from dilu.eval.config import DEFAULT_RL_MODEL
from dilu.eval.rl import train_rl


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--setting", default="lane-4-density-2")
    parser.add_argument("--timesteps", type=int, default=20_000, help="training decisions")
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument(
        "--full-traffic",
        action="store_true",
        help="train with the protocol's traffic (50 vehicles, 15 Hz; about 10x slower)",
    )
    parser.add_argument("--out", default=DEFAULT_RL_MODEL)
    args = parser.parse_args()

    setting = resolve_setting(args.setting).with_env("highway-fast-v0")
    if not args.full_traffic:
        setting = setting.model_copy(update={"vehicles_count": 20, "simulation_frequency": 5})
    started = time.perf_counter()
    path = train_rl(
        args.out, setting=setting, env_id=None, timesteps=args.timesteps, seed=args.seed, verbose=1
    )
    print(f"saved {path} after {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
