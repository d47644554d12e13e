"""Does the brief question hold what the expert decides on? A tabular learner as a probe.

The distilled student reads the *brief* question (`HighwayDescriptor(style="brief")`) and
must find the expert's decision in it. This reads the numbers back out of the same
question text (`parse_brief`: the ego's lane, speed and level, and gap, relative speed,
TTC, acceleration and drift of each of the six neighbour slots), fits a gradient-boosted
classifier on a dataset's train split and reports how often it agrees with the expert on
the validation split, by action. With ``--drive`` the fitted classifier also drives, in
closed loop, episodes of seeds outside the protocol's, asking the same question the
student is asked at each decision. A learner that sees only the question text and drives
well shows the information is there and a student's failures are its own learning.

    nice -n 5 .venv/bin/python -m benchmarks.description_probe runs/ds-r3-all \
        --drive lane-5-density-2.5 lane-5-density-3 --seeds 21000-21009

It needs scikit-learn (installed with sentence-transformers, which depends on it).
"""

from __future__ import annotations

import argparse
import re
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from benchmarks.confusion import confusion_rows
from benchmarks.teacher_success import parse_seeds
from dilu.config import PROTOCOL_SEEDS
from dilu.types import Action, Decision, DecisionPath, DecodeStatus, Scene

SLOTS = ("Ahead", "Behind", "Left ahead", "Left behind", "Right ahead", "Right behind")
"""The neighbour slots of a brief question, in the order it lists them."""

_EGO = re.compile(r"Lane (\d+) of (\d+) \(0 leftmost\), (-?\d+(?:\.\d+)?) m/s(?:, level (\d+))?")
_NUMBER = r"(-?\d+(?:\.\d+)?)"
_FIELDS = {
    "gap": re.compile(_NUMBER + r" m\b"),
    "rel": re.compile(r"rel " + _NUMBER),
    "ttc": re.compile(r"TTC " + _NUMBER),
    "acc": re.compile(r"acc " + _NUMBER),
}
_ABSENT = {"gap": 200.0, "rel": 0.0, "ttc": 99.0, "acc": 0.0}
"""What a slot with no vehicle reads as: far away, not closing."""


def parse_brief(question: str) -> dict[str, float]:
    """The numbers of a brief question, by name (every question gives the same names).

    Raises:
        ValueError: the text is not a brief question (its first line does not start
            ``Lane N of M (0 leftmost), S m/s``).
    """
    lines = question.split("\n")
    ego = _EGO.match(lines[0])
    if ego is None:
        raise ValueError(f"not a brief question: {lines[0]!r}")
    lane, lanes, speed, level = ego.groups()
    features = {
        "lane": float(lane),
        "lanes_right": float(int(lanes) - 1 - int(lane)),
        "speed": float(speed),
        "level": float(level or 0),
        "moving_left": float("moving left" in lines[0]),
        "moving_right": float("moving right" in lines[0]),
    }
    said = {}
    for line in lines[1:]:
        name, _, text = line.partition(":")
        said[name] = text.strip()
    for slot in SLOTS:
        text = said.get(slot, said.get(slot.split()[0], "none."))
        key = slot.lower().replace(" ", "_")
        present = not (text.startswith("none") or text.startswith("no lane"))
        features[f"{key}_present"] = float(present)
        features[f"{key}_no_lane"] = float(text.startswith("no lane"))
        features[f"{key}_side_by_side"] = float(text.startswith("side by side"))
        for field, pattern in _FIELDS.items():
            found = pattern.search(text) if present else None
            value = float(found.group(1)) if found else _ABSENT[field]
            if field == "gap" and text.startswith("side by side"):
                value = 0.0
            features[f"{key}_{field}"] = value
        features[f"{key}_moving_left"] = float("moving left" in text)
        features[f"{key}_moving_right"] = float("moving right" in text)
    return features


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path, help="a dataset folder of brief questions")
    parser.add_argument("--drive", nargs="*", default=[], help="settings to drive in closed loop")
    parser.add_argument("--seeds", type=parse_seeds, default=parse_seeds("21000-21009"))
    parser.add_argument("--curve", action="store_true", help="also fit on 150-1200 samples")
    args = parser.parse_args(argv)
    if args.drive and set(args.seeds) & set(PROTOCOL_SEEDS):
        parser.error("drive seeds outside the protocol's: this probe is for choosing recipes")

    from sklearn.ensemble import GradientBoostingClassifier

    from dilu.distill.dataset import read_samples

    train = read_samples(args.dataset, "train")
    validation = read_samples(args.dataset, "validation")
    names = sorted(parse_brief(train[0].messages[-1].content))

    def matrix(questions: Sequence[str]) -> np.ndarray:
        rows = [parse_brief(q) for q in questions]
        return np.array([[row[n] for n in names] for row in rows])

    x_train = matrix([s.messages[-1].content for s in train])
    y_train = np.array([s.action.name for s in train])
    x_val = matrix([s.messages[-1].content for s in validation])
    y_val = [s.action.name for s in validation]
    probe = GradientBoostingClassifier(random_state=0).fit(x_train, y_train)
    predicted = list(probe.predict(x_val))
    agree = sum(p == y for p, y in zip(predicted, y_val, strict=True))
    common = Counter(y_val).most_common(1)[0]
    print(
        f"{len(train)} train and {len(validation)} validation samples of {args.dataset}; "
        f"{len(names)} numbers read from each question"
    )
    print(f"train agreement {np.mean(probe.predict(x_train) == y_train):.1%}")
    print(
        f"validation agreement {agree} / {len(y_val)} ({agree / len(y_val):.1%}); "
        f"always {common[0]}: {common[1] / len(y_val):.1%}"
    )
    print("\n".join(confusion_rows(zip(y_val, predicted, strict=True), "probe")))
    if args.curve:
        for n in (150, 300, 600, 900, 1200):
            if n > len(train):
                break
            scores = []
            for seed in range(3):
                pick = np.random.default_rng(seed).permutation(len(train))[:n]
                fit = GradientBoostingClassifier(random_state=0).fit(x_train[pick], y_train[pick])
                scores.append(np.mean(fit.predict(x_val) == np.array(y_val)))
            print(f"fitted on {n}: validation agreement {np.mean(scores):.1%} (3 draws)")
    if args.drive:
        _drive(probe, names, args.drive, args.seeds)
    return 0


def _drive(probe: object, names: list[str], settings: Sequence[str], seeds: list[int]) -> None:
    from dilu.agent import DriverAgent
    from dilu.envs.highway import HighwayEnvironment
    from dilu.episode import run_episode
    from dilu.llm.llama_cpp import LlamaCppClient
    from dilu.policy import Policy
    from dilu.prompt import PromptStyle

    # The student's own question; the client loads no model, it is never asked.
    asker = DriverAgent(
        LlamaCppClient("smollm2-135m", preload=False),
        None,
        few_shot=0,
        prompt=PromptStyle(description="brief", risk_facts=True),
    )
    classes = [Action[c] for c in probe.classes_]  # type: ignore[attr-defined]

    class ProbePolicy(Policy):
        name = "description-probe"

        def decide(self, scene: Scene) -> Decision:
            features = parse_brief(asker.prompt(scene)[-1].content)
            row = np.array([[features[n] for n in names]])
            odds = probe.predict_proba(row)[0]  # type: ignore[attr-defined]
            ranked = [classes[i] for i in np.argsort(-odds)]
            action = next(a for a in ranked if a in scene.available_actions)
            return Decision(action=action, status=DecodeStatus.PARSED, path=DecisionPath.RULE)

    print("| setting | completed | success steps (sorted) | lane changes / episode |")
    print("|---|---|---|---|")
    for setting in settings:
        with HighwayEnvironment(setting) as env:
            results = [run_episode(ProbePolicy(), env, seed) for seed in seeds]
            done = sum(r.success_steps == env.max_decisions for r in results)
            changes = sum(
                s.decision.action in (Action.LANE_LEFT, Action.LANE_RIGHT)
                for r in results
                for s in r.steps
            )
            steps = sorted(r.success_steps for r in results)
            print(
                f"| {setting} | {done} / {len(results)} | {steps} | {changes / len(results):.1f} |",
                flush=True,
            )


if __name__ == "__main__":
    sys.exit(main())
