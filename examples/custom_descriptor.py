"""Change what the LLM reads: a `Descriptor` that reports headways in seconds.

It keeps the default description and adds, for the vehicle ahead in each lane, the
time it takes the ego to cover the gap at its current speed. The key stays the
default's, so stored memories still match.

Run: python examples/custom_descriptor.py
"""

from __future__ import annotations

from dilu import Descriptor, HighwayDescriptor, ScenarioText, Scene
from dilu.describe.neighbours import find_neighbours


class HeadwayDescriptor(Descriptor):
    """The default description plus time headways to the vehicles ahead."""

    def __init__(self) -> None:
        self.base = HighwayDescriptor()

    def describe(self, scene: Scene) -> ScenarioText:
        text = self.base.describe(scene)
        lines = []
        for slot, neighbour in find_neighbours(scene).items():
            if neighbour is None or not slot.endswith("ahead") or scene.ego.speed <= 0:
                continue
            headway = neighbour.gap_m / scene.ego.speed
            lines.append(f"Time headway to the vehicle {slot.replace('_', ' ')}: {headway:.1f} s.")
        description = text.description + ("\n" + "\n".join(lines) if lines else "")
        return text.model_copy(update={"description": description})


if __name__ == "__main__":
    from dilu import HighwayEnvironment

    with HighwayEnvironment("lane-4-density-2") as env:
        scene = env.reset(seed=5838)
    print(HeadwayDescriptor().describe(scene).description)
