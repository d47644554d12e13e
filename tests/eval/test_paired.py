from __future__ import annotations

import itertools
import math

import pytest

from dilu.eval.paired import (
    mcnemar_exact,
    paired_comparison,
    paired_table,
    wilcoxon_signed_rank,
)
from dilu.eval.report import AgentInfo, EpisodeRecord, EvaluationReport
from dilu.types import (
    Action,
    Decision,
    DecisionPath,
    DecodeStatus,
    EpisodeOutcome,
    EpisodeResult,
    Scene,
    StepRecord,
    VehicleState,
)


def _record(agent: str, seed: int, steps: int, crashed: bool) -> EpisodeRecord:
    records = [
        StepRecord(
            step=i,
            scene=Scene(
                step=i,
                lanes_count=4,
                ego=VehicleState(id=0, lane=1, x=10.0 * i, y=4.0, speed=20.0),
                available_actions=list(Action),
            ),
            decision=Decision(
                action=Action.IDLE,
                status=DecodeStatus.PARSED,
                path=DecisionPath.LLM,
                latency_s=0.1,
            ),
            env_seconds=0.01,
        )
        for i in range(steps)
    ]
    result = EpisodeResult(
        seed=seed,
        setting="lane-4-density-2",
        steps=records,
        success_steps=steps - 1 if crashed else steps,
        crashed=crashed,
        outcome=EpisodeOutcome.COLLISION if crashed else EpisodeOutcome.COMPLETED,
        wall_seconds=1.0,
    )
    return EpisodeRecord.from_episode(
        result,
        agent=AgentInfo(name=agent, kind="dilu"),
        env_id="highway-v0",
        seed=seed,
        max_steps=None,
        task_fingerprint="f",
    )


def _brute_force_p(diffs: list[float]) -> float:
    """The exact two-sided signed-rank p-value by enumerating every sign assignment."""
    nonzero = [d for d in diffs if d != 0]
    magnitudes = sorted(abs(d) for d in nonzero)
    ranks = {
        m: (magnitudes.index(m) + len(magnitudes) - magnitudes[::-1].index(m) + 1) / 2
        for m in magnitudes
    }
    r = [ranks[abs(d)] for d in nonzero]
    total = sum(r)
    observed = abs(sum(x for x, d in zip(r, nonzero, strict=True) if d > 0) - total / 2)
    hits = sum(
        abs(sum(x for x, s in zip(r, signs, strict=True) if s) - total / 2) >= observed - 1e-9
        for signs in itertools.product((0, 1), repeat=len(r))
    )
    return hits / 2 ** len(r)


def test_mcnemar_is_twice_the_binomial_tail() -> None:
    # 13 seeds won only by one agent, 4 only by the other: 2 * P(X <= 4), X ~ Bin(17, 1/2).
    expected = 2 * sum(math.comb(17, i) for i in range(5)) / 2**17
    assert mcnemar_exact(13, 4) == pytest.approx(expected)
    assert mcnemar_exact(4, 13) == mcnemar_exact(13, 4)
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(3, 3) == 1.0
    with pytest.raises(ValueError, match="non-negative"):
        mcnemar_exact(-1, 2)


def test_signed_rank_is_exact_without_ties() -> None:
    # Five positive differences of distinct size: only the all-positive and all-negative
    # assignments are as extreme, p = 2 / 32.
    w, p = wilcoxon_signed_rank([1, 2, 3, 4, 5], [0, 0, 0, 0, 0])
    assert w == 15
    assert p == pytest.approx(2 / 32)
    assert wilcoxon_signed_rank([3, 3], [3, 3]) == (0.0, 1.0)


@pytest.mark.parametrize(
    "diffs",
    [[1, -2, 3, 4, -5, 6, 7], [2, 2, -2, 1, 3, 3, 0, -1], [1, 1, 1, 1], [5, -5, 0, 2, 2, -1]],
)
def test_signed_rank_counts_ties_exactly(diffs: list[float]) -> None:
    _, p = wilcoxon_signed_rank(diffs, [0.0] * len(diffs))
    assert p == pytest.approx(_brute_force_p(diffs))


def test_signed_rank_needs_equal_lengths() -> None:
    with pytest.raises(ValueError, match="differ in length"):
        wilcoxon_signed_rank([1, 2], [1])


def test_large_samples_use_the_normal_approximation() -> None:
    a = [float(i) for i in range(1, 81)]
    _, p = wilcoxon_signed_rank(a, [0.0] * 80)
    assert 0 < p < 1e-10


def test_paired_comparison_pairs_by_seed() -> None:
    records = [
        _record("a", 1, 30, False),
        _record("b", 1, 30, False),
        _record("a", 2, 30, False),
        _record("b", 2, 5, True),
        _record("a", 3, 8, True),
        _record("b", 3, 3, True),
        _record("a", 4, 30, False),  # b has no episode on seed 4: not paired
    ]
    report = EvaluationReport(records=records)
    c = paired_comparison(report, "a", "b", "lane-4-density-2")
    assert (c.pairs, c.both, c.only_a, c.only_b, c.neither) == (3, 1, 1, 0, 1)
    assert c.mcnemar_p == 1.0
    # Success steps: a 30 / 30 / 7, b 30 / 4 / 2 (a crash counts the steps before it).
    assert (c.ss_median_a, c.ss_median_b) == (30, 4)
    assert (c.ss_a_higher, c.ss_b_higher) == (2, 0)
    assert c.wilcoxon_p == pytest.approx(_brute_force_p([0.0, 26.0, 5.0]))
    table = paired_table(report, [("a", "b")])
    assert "| a | b | lane-4-density-2 | 3 | 1 / 1 / 0 / 1 | 1 |" in table
    with pytest.raises(ValueError, match="no finished episodes of agent 'c'"):
        paired_comparison(report, "a", "c", "lane-4-density-2")
    assert paired_table(report, [("a", "c")]) == "", "no rows: no table at all"
