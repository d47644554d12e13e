"""Plots of evaluations (success-steps box plots, success rates) and of learning runs.

Figures are drawn on matplotlib's object API (no pyplot state), so plotting is safe
in threads and never opens a window.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from dilu.errors import ConfigError, MissingDependencyError
from dilu.eval.report import EpisodeRecord, EvaluationReport, summarise
from dilu.types import EpisodeOutcome, ExperienceKind

if TYPE_CHECKING:
    from dilu.learning.records import LearningEpisode

__all__ = ["plot_learning", "plot_success_rate", "plot_success_steps", "save_plots"]

# matplotlib's tab10, then tab20's lighter shades: distinct for up to 20 agents.
_PALETTE = (
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd",
    "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf",
    "#aec7e8", "#ffbb78", "#98df8a", "#ff9896", "#c5b0d5",
    "#c49c94", "#f7b6d2", "#c7c7c7", "#dbdb8d", "#9edae5",
)  # fmt: skip
_SHOT_COLOURS = _PALETTE
_OTHER_COLOUR = "#B0B0B0"


def _figure(
    width: float,
    height: float,
    *,
    layout: Literal["constrained", "tight"] = "constrained",
    what: str = "Evaluation plots",
) -> Any:
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise MissingDependencyError("matplotlib", "plots", what) from exc
    return Figure(figsize=(width, height), layout=layout)


def _max_decisions(records: Sequence[EpisodeRecord]) -> int:
    limits = [r.max_steps for r in records if r.max_steps is not None]
    observed = max((r.success_steps for r in records), default=0)
    if limits:
        return max(max(limits), observed)
    return max(30, observed)


def plot_success_steps(report: EvaluationReport) -> Any:
    """Box plots of success steps: one panel per setting.

    DiLu agents with a known memory size and shot count are grouped by memory size,
    one box per shot count (the paper's figure); every other agent (the baselines)
    gets its own grey box to the right.

    Returns:
        A matplotlib ``Figure``.

    Raises:
        MissingDependencyError: matplotlib is not installed.
    """
    settings = report.settings or ["(no episodes)"]
    fig = _figure(max(6.0, 4.5 * len(settings)), 4.8)
    axes = fig.subplots(1, len(settings), squeeze=False, sharey=True)[0]
    ceiling = _max_decisions(report.records)
    for ax, setting in zip(axes, settings, strict=True):
        records = report.select(setting=setting)
        grid = [r for r in records if r.agent.memory_size is not None and r.agent.shots is not None]
        others = [r for r in records if r not in grid]
        sizes = sorted({r.agent.memory_size for r in grid if r.agent.memory_size is not None})
        shots = sorted({r.agent.shots for r in grid if r.agent.shots is not None and r.agent.shots})
        data: list[list[int]] = []
        positions: list[float] = []
        colours: list[str] = []
        ticks: list[float] = []
        labels: list[str] = []
        x = 0.0
        width = 0.8 / max(len(shots), 1)
        # Boxes standing on fewer episodes than the fullest one say how many.
        full = max((len(report.select(a, setting)) for a in report.agents), default=0)
        for size in sizes:
            group = [r for r in grid if r.agent.memory_size == size]
            present = [k for k in shots if any(r.agent.shots == k for r in group)] or [0]
            start = x - width * (len(present) - 1) / 2
            for i, k in enumerate(present):
                values = [r.success_steps for r in group if (r.agent.shots or 0) == k]
                if not values:
                    continue
                data.append(values)
                positions.append(start + i * width)
                colours.append(
                    _SHOT_COLOURS[shots.index(k) % len(_SHOT_COLOURS)]
                    if k in shots
                    else _OTHER_COLOUR
                )
            ticks.append(x)
            fewest = min(len([r for r in group if (r.agent.shots or 0) == k]) for k in present)
            labels.append(f"memory {size}" + (f"\n(n={fewest})" if fewest < full else ""))
            x += 1.0
        for agent in dict.fromkeys(r.agent.name for r in others):
            values = [r.success_steps for r in others if r.agent.name == agent]
            data.append(values)
            positions.append(x)
            colours.append(_OTHER_COLOUR)
            ticks.append(x)
            labels.append(agent + (f"\n(n={len(values)})" if len(values) < full else ""))
            x += 1.0
        if data:
            boxes = ax.boxplot(
                data,
                positions=positions,
                widths=width * 0.9 if grid else 0.6,
                patch_artist=True,
                showfliers=True,
            )
            for patch, colour in zip(boxes["boxes"], colours, strict=True):
                patch.set_facecolor(colour)
                patch.set_alpha(0.85)
            for median in boxes["medians"]:
                median.set_color("black")
        ax.set_xticks(
            ticks,
            labels,
            rotation=30 if len(ticks) > 4 else 0,
            ha="right" if len(ticks) > 4 else "center",
        )
        ax.set_title(setting)
        ax.set_ylim(-0.5, ceiling + 1)
        ax.axhline(ceiling, color="#888888", linewidth=0.8, linestyle=":")
        ax.grid(axis="y", alpha=0.3)
        if shots:
            from matplotlib.patches import Patch

            handles = [
                Patch(facecolor=_SHOT_COLOURS[i % len(_SHOT_COLOURS)], label=f"{k}-shot")
                for i, k in enumerate(shots)
            ]
            ax.legend(handles=handles, title="recalled", loc="lower right", fontsize="small")
    axes[0].set_ylabel("success steps (decisions before the first collision)")
    gridded = any(
        r.agent.memory_size is not None and r.agent.shots is not None for r in report.records
    )
    fig.suptitle("Success steps by memory size and shots" if gridded else "Success steps by agent")
    return fig


def plot_success_rate(report: EvaluationReport) -> Any:
    """Grouped bars of success rate (%) per setting, one bar per agent.

    Each bar carries its 95 % Wilson interval (`Summary.success_low` / `success_high`) as an
    error bar: at 17 episodes a bar of 18 % spans about 6 to 41 %.

    Returns:
        A matplotlib ``Figure``.

    Raises:
        MissingDependencyError: matplotlib is not installed.
    """
    agents = report.agents
    settings = report.settings
    fig = _figure(max(6.0, 1.2 + 0.45 * len(agents) * max(len(settings), 1)), 4.5)
    ax = fig.add_subplot()
    width = 0.8 / max(len(agents), 1)
    counts = [len(report.select(a, st)) for a in agents for st in settings]
    full = max(counts, default=0)
    for i, agent in enumerate(agents):
        rates: list[float] = []
        xs: list[float] = []
        labels: list[str] = []
        below: list[float] = []
        above: list[float] = []
        for j, setting in enumerate(settings):
            records = report.select(agent, setting)
            if records:
                summary = summarise(records)
                rate = 100.0 * summary.success_rate
                below.append(rate - 100.0 * summary.success_low)
                above.append(100.0 * summary.success_high - rate)
                rates.append(rate)
                xs.append(j - 0.4 + width * (i + 0.5))
                # Say how few episodes a bar stands on when coverage is partial.
                labels.append(
                    f"{rate:.0f}" + (f"\nn={len(records)}" if len(records) < full else "")
                )
        bars = ax.bar(
            xs,
            rates,
            width * 0.95,
            label=agent,
            color=_PALETTE[i % len(_PALETTE)],
            yerr=[below, above],
            error_kw={"elinewidth": 0.8, "capsize": 2, "ecolor": "0.3"},
        )
        ax.bar_label(bars, labels=labels, fontsize="x-small", padding=1)
    ax.set_xticks(range(len(settings)), settings)
    ax.set_ylim(0, 110)
    ax.set_ylabel("success rate (%)")
    ax.set_xlabel("setting")
    ax.set_title("Success rate by setting")
    ax.grid(axis="y", alpha=0.3)
    if agents:
        ax.legend(title="agent", fontsize="small", loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return fig


def save_plots(report: EvaluationReport, folder: str | os.PathLike[str]) -> list[Path]:
    """Draw both plots and save each as PNG and SVG in ``folder``.

    Returns:
        The files written.

    Raises:
        MissingDependencyError: matplotlib is not installed.
    """
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for name, draw in (("success_steps", plot_success_steps), ("success_rate", plot_success_rate)):
        fig = draw(report)
        for suffix in ("png", "svg"):
            path = out / f"{name}.{suffix}"
            fig.savefig(path, dpi=150)
            written.append(path)
    return written


def plot_learning(episodes: Sequence[LearningEpisode], path: str | os.PathLike[str]) -> Path:
    """Plot success steps per learning episode and the memory's size by kind, as a PNG.

    Args:
        episodes: learning-log entries (`dilu.learning.LearningEpisode`), in the order
            they ran.
        path: the PNG file to write.

    Returns:
        The path written.

    Raises:
        MissingDependencyError: matplotlib is not installed.
        ConfigError: ``episodes`` is empty.
    """
    if not episodes:
        raise ConfigError("plot_learning() got no episodes; run some learning episodes first")
    fig = _figure(8, 6, layout="tight", what="Plotting a learning run")
    from matplotlib.patches import Patch
    from matplotlib.ticker import MaxNLocator

    xs = list(range(1, len(episodes) + 1))
    outcome_colours = {
        EpisodeOutcome.COMPLETED: "#2e7d32",
        EpisodeOutcome.STOPPED: "#9e9e9e",
        EpisodeOutcome.COLLISION: "#c62828",
        EpisodeOutcome.ERROR: "#000000",
    }
    kind_colours = {
        ExperienceKind.SEED: "#9e9e9e",
        ExperienceKind.SUCCESS: "#1f77b4",
        ExperienceKind.CORRECTION: "#ff7f0e",
    }
    top, bottom = fig.subplots(2, 1, sharex=True)
    colours = [outcome_colours[e.outcome] for e in episodes]
    steps = [e.success_steps for e in episodes]
    top.bar(xs, steps, color=colours)
    # A dot on every bar, so an episode that crashed at once (0 steps) still shows.
    top.scatter(xs, steps, color=colours, s=12, zorder=3)
    top.set_ylabel("success steps")
    top.set_title(f"Learning on {episodes[0].setting} ({episodes[0].mode} mode)")
    seen = [o for o in outcome_colours if any(e.outcome is o for e in episodes)]
    top.legend(
        handles=[Patch(color=outcome_colours[o], label=o.value) for o in seen],
        loc="upper left",
        fontsize="small",
    )
    base = [0] * len(episodes)
    for kind, colour in kind_colours.items():
        counts = [e.memory_by_kind.get(kind.value, 0) for e in episodes]
        bottom.bar(xs, counts, bottom=base, color=colour, label=kind.value)
        base = [b + c for b, c in zip(base, counts, strict=True)]
    bottom.set_ylabel("memories after the episode")
    bottom.set_xlabel("learning episode")
    bottom.legend(loc="upper left", fontsize="small")
    bottom.xaxis.set_major_locator(MaxNLocator(integer=True))
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    return out
