"""Change what the LLM reads: a `Descriptor` that adds time headways to the description.

It keeps the default description and adds, for the nearest vehicle ahead in the ego's
lane and in each neighbouring lane, how many seconds the ego needs to close the
bumper-to-bumper gap at its current speed. The key stays the default's, so stored
memories still match.

Run: python examples/custom_descriptor.py
"""

from __future__ import annotations

from dilu import Descriptor, DriverAgent, HighwayDescriptor, HighwayEnvironment, ScenarioText, Scene
from dilu.describe.neighbours import find_neighbours
from dilu.testing import ScriptedLLM

_WHERE = {
    "ahead": "ahead in your lane",
    "left_ahead": "ahead in the lane to your left",
    "right_ahead": "ahead in the lane to your right",
}


class HeadwayDescriptor(Descriptor):
    """The default description plus time headways to the vehicles ahead."""

    def __init__(self) -> None:
        self.base = HighwayDescriptor()

    def describe(self, scene: Scene) -> ScenarioText:
        text = self.base.describe(scene)
        lines = []
        for slot, neighbour in find_neighbours(scene).items():
            if neighbour is None or slot not in _WHERE or scene.ego.speed <= 0:
                continue
            headway = max(neighbour.gap_m, 0.0) / scene.ego.speed
            lines.append(f"Time headway to the vehicle {_WHERE[slot]}: {headway:.1f} s.")
        description = "\n".join([text.description, *lines])
        return text.model_copy(update={"description": description})


if __name__ == "__main__":
    with HighwayEnvironment("lane-4-density-2") as env:
        print(HeadwayDescriptor().describe(env.reset(seed=5838)).description)

        # The agent takes it like any other component; the LLM now reads the headways.
        agent = DriverAgent(ScriptedLLM.always(1), descriptor=HeadwayDescriptor(), few_shot=0)
        result = agent.run_episode(env, seed=5838, max_steps=2)
    question = result.steps[-1].decision.prompt[-1].content
    added = [line for line in question.splitlines() if line.startswith("Time headway")]
    print("\nWhat the LLM read at the second decision, besides the default text:")
    print("\n".join(added))
