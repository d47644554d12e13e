"""Paired tests between two agents evaluated on the same seeds.

Every agent of an evaluation drives the same seeds, so two agents' episodes pair up by
(setting, seed) and the comparison can use the pairing: McNemar's exact test on success
(only the seeds where exactly one of the two succeeded carry information) and the
Wilcoxon signed-rank test on success steps. Both are exact at the protocol's 17 seeds;
no SciPy needed.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Sequence
from statistics import NormalDist, median

from pydantic import BaseModel, ConfigDict

from dilu.eval.report import EvaluationReport, format_cell
from dilu.types import EpisodeOutcome

__all__ = [
    "PairedComparison",
    "mcnemar_exact",
    "paired_comparison",
    "paired_table",
    "wilcoxon_signed_rank",
]

# Above this many non-zero differences the signed-rank test uses the normal approximation.
_EXACT_MAX = 60


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value for ``only_a`` and ``only_b`` discordant pairs.

    Under the null each discordant pair favours either side with probability 1/2, so the
    p-value is twice the binomial tail of the smaller count, capped at 1.

    Raises:
        ValueError: a count is negative.
    """
    if only_a < 0 or only_b < 0:
        raise ValueError(f"discordant counts must be non-negative, got {only_a}, {only_b}")
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / float(2**n)
    return min(1.0, 2.0 * tail)


def _ranks(values: Sequence[float]) -> list[float]:
    """Average ranks (1-based) of ``values``, ties sharing the mean of their ranks."""
    order = sorted(range(len(values)), key=lambda i: values[i])
    ranks = [0.0] * len(values)
    i = 0
    while i < len(order):
        j = i
        while j + 1 < len(order) and values[order[j + 1]] == values[order[i]]:
            j += 1
        for k in range(i, j + 1):
            ranks[order[k]] = (i + j) / 2 + 1
        i = j + 1
    return ranks


def wilcoxon_signed_rank(a: Sequence[float], b: Sequence[float]) -> tuple[float, float]:
    """The Wilcoxon signed-rank test of paired samples ``a`` and ``b``, two-sided.

    Zero differences are dropped (Wilcoxon's convention); tied absolute differences share
    their average rank. With up to 60 non-zero differences the p-value is exact: the
    distribution of the positive rank sum is counted over every sign assignment of the
    observed ranks, ties included. Above that, the normal approximation with the tie
    correction.

    Returns:
        ``(W+, p)``: the sum of the ranks of the positive differences ``a - b``, and the
        two-sided p-value (1.0 when every difference is zero).

    Raises:
        ValueError: the samples differ in length.
    """
    if len(a) != len(b):
        raise ValueError(f"paired samples differ in length: {len(a)} and {len(b)}")
    diffs = [x - y for x, y in zip(a, b, strict=True) if x != y]
    n = len(diffs)
    if n == 0:
        return 0.0, 1.0
    ranks = _ranks([abs(d) for d in diffs])
    w_plus = sum(r for r, d in zip(ranks, diffs, strict=True) if d > 0)
    total = n * (n + 1) / 2
    if n <= _EXACT_MAX:
        # Ranks are multiples of 1/2: count sign assignments by twice the rank sum.
        doubled = [round(2 * r) for r in ranks]
        counts = [0] * (sum(doubled) + 1)
        counts[0] = 1
        reach = 0
        for r in doubled:
            for s in range(reach, -1, -1):
                if counts[s]:
                    counts[s + r] += counts[s]
            reach += r
        observed = round(2 * w_plus)
        mirror = round(2 * total) - observed
        low, high = min(observed, mirror), max(observed, mirror)
        tail = sum(counts[: low + 1]) + sum(counts[high:])
        if low == high:
            tail = sum(counts)
        return w_plus, min(1.0, tail / float(2**n))
    mean = total / 2
    ties = Counter(ranks)
    variance = n * (n + 1) * (2 * n + 1) / 24 - sum(t**3 - t for t in ties.values()) / 48
    z = (w_plus - mean) / math.sqrt(variance)
    return w_plus, min(1.0, 2 * (1 - NormalDist().cdf(abs(z))))


class PairedComparison(BaseModel):
    """Agent ``a`` against agent ``b`` on one setting, paired by seed.

    Attributes:
        a, b: the agents' names.
        setting: the setting.
        pairs: seeds both agents have a finished (not ``error``) episode on.
        both, only_a, only_b, neither: seeds by which of the two succeeded.
        mcnemar_p: McNemar's exact two-sided p-value on success.
        ss_median_a, ss_median_b: median success steps over the paired seeds.
        ss_a_higher, ss_b_higher: seeds where that agent's success steps are higher.
        wilcoxon_p: the signed-rank two-sided p-value on success steps.
    """

    model_config = ConfigDict(frozen=True)

    a: str
    b: str
    setting: str
    pairs: int
    both: int
    only_a: int
    only_b: int
    neither: int
    mcnemar_p: float
    ss_median_a: float | None
    ss_median_b: float | None
    ss_a_higher: int
    ss_b_higher: int
    wilcoxon_p: float


def paired_comparison(report: EvaluationReport, a: str, b: str, setting: str) -> PairedComparison:
    """Compare agents ``a`` and ``b`` of ``report`` on ``setting`` over their common seeds.

    Raises:
        ValueError: ``report`` has no episodes of ``a`` or ``b`` on ``setting``.
    """
    records = {}
    for name in (a, b):
        found = {
            r.seed: r for r in report.select(name, setting) if r.outcome is not EpisodeOutcome.ERROR
        }
        if not found:
            raise ValueError(
                f"no finished episodes of agent {name!r} on {setting!r}; the report has "
                f"agents {report.agents} on settings {report.settings}"
            )
        records[name] = found
    seeds = sorted(set(records[a]) & set(records[b]))
    wins = [(records[a][s].succeeded, records[b][s].succeeded) for s in seeds]
    ss_a = [float(records[a][s].success_steps) for s in seeds]
    ss_b = [float(records[b][s].success_steps) for s in seeds]
    only_a = sum(x and not y for x, y in wins)
    only_b = sum(y and not x for x, y in wins)
    return PairedComparison(
        a=a,
        b=b,
        setting=setting,
        pairs=len(seeds),
        both=sum(x and y for x, y in wins),
        only_a=only_a,
        only_b=only_b,
        neither=sum(not x and not y for x, y in wins),
        mcnemar_p=mcnemar_exact(only_a, only_b),
        ss_median_a=median(ss_a) if ss_a else None,
        ss_median_b=median(ss_b) if ss_b else None,
        ss_a_higher=sum(x > y for x, y in zip(ss_a, ss_b, strict=True)),
        ss_b_higher=sum(y > x for x, y in zip(ss_a, ss_b, strict=True)),
        wilcoxon_p=wilcoxon_signed_rank(ss_a, ss_b)[1],
    )


def paired_table(
    report: EvaluationReport,
    pairs: Iterable[tuple[str, str]],
    settings: Sequence[str] | None = None,
) -> str:
    """A markdown table of `paired_comparison` for each pair on each setting it ran on.

    Pairs where either agent has no finished episode on a setting are left out of that
    setting's rows; with no row left the table is the empty string.
    """
    lines = [
        "| a | b | setting | seeds | both / only a / only b / neither | McNemar p "
        "| SS median a / b | SS higher a / b | Wilcoxon p |",
        "|" + "---|" * 9,
    ]
    for a, b in pairs:
        for setting in settings or report.settings:
            try:
                c = paired_comparison(report, a, b, setting)
            except ValueError:  # one of the two has no finished episode on this setting
                continue
            lines.append(
                f"| {a} | {b} | {setting} | {c.pairs} "
                f"| {c.both} / {c.only_a} / {c.only_b} / {c.neither} | {c.mcnemar_p:.3g} "
                f"| {format_cell(c.ss_median_a, 'g')} / {format_cell(c.ss_median_b, 'g')} "
                f"| {c.ss_a_higher} / {c.ss_b_higher} | {c.wilcoxon_p:.3g} |"
            )
    return "\n".join(lines) + "\n" if len(lines) > 2 else ""
