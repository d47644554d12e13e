from __future__ import annotations

from pathlib import Path

import pytest

from dilu.eval.report import AgentInfo, EpisodeRecord, EvaluationReport, wilson_interval
from dilu.types import EpisodeOutcome

pytest.importorskip("matplotlib")

from matplotlib.container import BarContainer  # noqa: E402

from dilu.eval.plots import plot_success_rate, plot_success_steps, save_plots  # noqa: E402


def _record(agent: AgentInfo, setting: str, seed: int, steps: int) -> EpisodeRecord:
    outcome = EpisodeOutcome.COMPLETED if steps == 30 else EpisodeOutcome.COLLISION
    return EpisodeRecord(
        agent=agent,
        setting=setting,
        env_id="highway-v0",
        seed=seed,
        task_fingerprint="f",
        episode_id=f"{agent.name}-{seed}",
        outcome=outcome,
        success_steps=steps,
        decisions=steps,
        crashed=outcome is EpisodeOutcome.COLLISION,
        started_at="2026-01-01T00:00:00Z",
    )


def _report() -> EvaluationReport:
    agents = [AgentInfo(name="always-idle", kind="idle"), AgentInfo(name="teacher", kind="teacher")]
    agents.append(AgentInfo(name="dilu-mem0", kind="dilu", memory_size=0, shots=0))
    agents += [
        AgentInfo(name=f"dilu-mem{m}-{k}shot", kind="dilu", memory_size=m, shots=k)
        for m in (5, 20)
        for k in (1, 3)
    ]
    records = [
        _record(a, setting, seed, min(30, 3 + 5 * i + seed % 7))
        for i, a in enumerate(agents)
        for setting in ("lane-4-density-2", "lane-5-density-3")
        for seed in range(5)
    ]
    return EvaluationReport(records=records)


def test_success_steps_figure_groups_memory_and_shots() -> None:
    fig = plot_success_steps(_report())
    axes = fig.get_axes()
    assert [ax.get_title() for ax in axes] == ["lane-4-density-2", "lane-5-density-3"]
    labels = [t.get_text() for t in axes[0].get_xticklabels()]
    assert labels == ["memory 0", "memory 5", "memory 20", "always-idle", "teacher"]
    legend = axes[0].get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["1-shot", "3-shot"]
    assert "success steps" in axes[0].get_ylabel()
    assert fig._suptitle.get_text() == "Success steps by memory size and shots"


def test_success_rate_figure_has_a_bar_per_agent_and_setting() -> None:
    report = _report()
    fig = plot_success_rate(report)
    ax = fig.get_axes()[0]
    assert ax.get_title() == "Success rate by setting"
    assert ax.get_ylabel() == "success rate (%)"
    assert len(ax.patches) == len(report.agents) * len(report.settings)
    assert [t.get_text() for t in ax.get_legend().get_texts()] == report.agents


def test_save_plots_writes_png_and_svg(tmp_path: Path) -> None:
    files = save_plots(_report(), tmp_path / "plots")
    assert sorted(p.name for p in files) == [
        "success_rate.png",
        "success_rate.svg",
        "success_steps.png",
        "success_steps.svg",
    ]
    for path in files:
        data = path.read_bytes()
        assert len(data) > 1000
        if path.suffix == ".png":
            assert data.startswith(b"\x89PNG")
        else:
            assert b"<svg" in data[:2000]


def test_plots_of_an_empty_report() -> None:
    empty = EvaluationReport()
    fig = plot_success_steps(empty)
    assert fig.get_axes()[0].get_title() == "(no episodes)"
    assert fig._suptitle.get_text() == "Success steps by agent"
    assert len(plot_success_rate(empty).get_axes()[0].patches) == 0


def test_success_rate_bars_carry_wilson_intervals() -> None:
    report = _report()
    ax = plot_success_rate(report).get_axes()[0]
    # The first agent's bars (always-idle), one per setting, and their error bars.
    bars = next(c for c in ax.containers if isinstance(c, BarContainer))
    segments = bars.errorbar.lines[2][0].get_segments()
    for setting, segment in zip(report.settings, segments, strict=True):
        records = report.select("always-idle", setting)
        low, high = wilson_interval(sum(r.succeeded for r in records), len(records))
        assert [y for _, y in segment] == pytest.approx([100 * low, 100 * high])
