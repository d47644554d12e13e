"""Small SVG charts drawn on the server, so the pages need no plotting library and no script."""

from __future__ import annotations

import html
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["OUTCOME_COLOURS", "CurvePoint", "learning_curve_svg"]

OUTCOME_COLOURS = {
    "completed": "#2e7d32",
    "stopped": "#9e9e9e",
    "collision": "#c62828",
    "error": "#000000",
    "unfinished": "#bdbdbd",
}
"""The colour of each episode outcome, as `dilu.eval.plots.plot_learning` draws them."""


@dataclass(frozen=True)
class CurvePoint:
    """One learning episode on the curve.

    Attributes:
        label: what a hover shows (the seed).
        success_steps: its bar's height.
        outcome: its bar's colour (an outcome value).
        memory_size: the store's size after it, drawn as a line.
    """

    label: str
    success_steps: int
    outcome: str
    memory_size: int


def learning_curve_svg(points: Sequence[CurvePoint], *, width: int = 760, height: int = 260) -> str:
    """Success steps per episode as bars coloured by outcome, and the memory's size as a line.

    Returns:
        An ``<svg>`` element; every text in it is escaped.
    """
    left, right, top, bottom = 44, 48, 12, 30
    plot_w, plot_h = width - left - right, height - top - bottom
    n = max(len(points), 1)
    steps_max = max([p.success_steps for p in points] + [1])
    size_max = max([p.memory_size for p in points] + [1])
    slot = plot_w / n
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
        f'viewBox="0 0 {width} {height}" role="img" aria-label="learning curve">',
        f'<rect x="{left}" y="{top}" width="{plot_w}" height="{plot_h}" '
        'fill="#fafafa" stroke="#ddd"/>',
    ]
    for frac in (0.0, 0.5, 1.0):
        y = top + plot_h * (1 - frac)
        parts.append(
            f'<text x="{left - 6}" y="{y + 4:.1f}" font-size="11" text-anchor="end">'
            f"{round(steps_max * frac)}</text>"
        )
        parts.append(
            f'<text x="{width - right + 6}" y="{y + 4:.1f}" font-size="11" fill="#1f77b4">'
            f"{round(size_max * frac)}</text>"
        )
    line: list[str] = []
    for i, p in enumerate(points):
        h = plot_h * p.success_steps / steps_max
        x = left + i * slot + slot * 0.15
        colour = OUTCOME_COLOURS.get(p.outcome, "#757575")
        tip = html.escape(
            f"{p.label}: {p.outcome}, {p.success_steps} success steps, memory {p.memory_size}"
        )
        parts.append(
            f'<rect x="{x:.1f}" y="{top + plot_h - h:.1f}" width="{slot * 0.7:.1f}" '
            f'height="{max(h, 1.5):.1f}" fill="{colour}"><title>{tip}</title></rect>'
        )
        cx = left + (i + 0.5) * slot
        cy = top + plot_h * (1 - p.memory_size / size_max)
        line.append(f"{cx:.1f},{cy:.1f}")
    if line:
        parts.append(
            f'<polyline points="{" ".join(line)}" fill="none" stroke="#1f77b4" stroke-width="2"/>'
        )
    parts.append(
        f'<text x="{left}" y="{height - 8}" font-size="11">bars: success steps per episode '
        "(colour: outcome)</text>"
    )
    parts.append(
        f'<text x="{width - right}" y="{height - 8}" font-size="11" text-anchor="end" '
        'fill="#1f77b4">line: memories after the episode</text>'
    )
    parts.append("</svg>")
    return "".join(parts)
