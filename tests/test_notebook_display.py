"""What a notebook shows for a bare episode result or evaluation report: escaped tables."""

from __future__ import annotations

from dilu import (
    Action,
    Decision,
    DecodeStatus,
    EpisodeOutcome,
    EpisodeResult,
    Scene,
    StepRecord,
    VehicleState,
)
from dilu.eval.report import AgentInfo, EpisodeRecord, EvaluationReport


def _episode(texts: list[str], crash_last: bool = False) -> EpisodeResult:
    steps = []
    for i, text in enumerate(texts):
        scene = Scene(
            step=i,
            lanes_count=3,
            ego=VehicleState(id=0, lane=1, x=20.0 * i, y=4.0, speed=20.0 + i),
            available_actions=list(Action),
        )
        decision = Decision(
            action=Action.SLOWER if i % 2 else Action.IDLE,
            status=DecodeStatus.REASKED if i == 1 else DecodeStatus.PARSED,
            raw_text=text,
            latency_s=1.25,
        )
        crashed = crash_last and i == len(texts) - 1
        steps.append(StepRecord(step=i, scene=scene, decision=decision, crashed=crashed))
    return EpisodeResult(
        seed=7,
        setting="lane-3-density-1",
        steps=steps,
        success_steps=len(texts) - (1 if crash_last else 0),
        crashed=crash_last,
        outcome=EpisodeOutcome.COLLISION if crash_last else EpisodeOutcome.STOPPED,
    )


def test_episode_table_has_one_row_per_decision_with_its_facts() -> None:
    shown = _episode(["Clear road.\nFinal decision: 1", "Car ahead.\nFinal decision: 4"], True)
    html = shown._repr_html_()
    assert "outcome=collision" in html and "success_steps=1" in html and "seed=7" in html
    assert html.count("<tr>") == 3  # the header and two decisions
    header = html[html.index("<thead>") : html.index("</thead>")]
    for column in ("step", "action", "decode", "speed (m/s)", "lane", "latency (s)", "reasoning"):
        assert f"<th>{column}</th>" in header
    second = html.split("<tr>")[3]
    assert ">SLOWER<" in second and ">reasked<" in second and ">21.0<" in second
    assert ">1.25<" in second and ">yes<" in second  # latency, and the crash
    assert "Car ahead. Final decision: 4" in second  # the reasoning on one line


def test_episode_table_escapes_text_and_shortens_long_reasoning() -> None:
    long = "<script>alert(1)</script> " + "because " * 40 + "\nFinal decision: 1"
    html = _episode([long])._repr_html_()
    assert "<script>" not in html and "&lt;script&gt;" in html
    cell = html[html.rindex("<td") : html.rindex("</td>")]
    assert "…" in cell and "Final decision: 1" in cell  # the full text stays in the tooltip
    shown = cell[cell.index(">") + 1 :]
    assert len(shown) < 130  # the visible part is one short line (escaped)


def test_episode_table_shows_the_error_of_a_failed_episode() -> None:
    failed = EpisodeResult(seed=1, setting="x", outcome=EpisodeOutcome.ERROR, error="boom <1>")
    assert "error: boom &lt;1&gt;" in failed._repr_html_()


def test_evaluation_report_renders_as_a_markdown_table() -> None:
    record = EpisodeRecord.from_episode(
        _episode(["Final decision: 1"] * 3),
        agent=AgentInfo(name="always-idle", kind="idle"),
        env_id="highway-v0",
        seed=7,
        max_steps=3,
        task_fingerprint="test",
    )
    shown = EvaluationReport(records=[record], notes=["a note"])._repr_markdown_()
    assert shown.startswith("| agent | setting |")
    assert "| always-idle | lane-3-density-1 | 1 |" in shown
    assert shown.rstrip().endswith("- a note")
