"""The confusion table of the distillation benchmarks: expert actions down, answers across."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence

from dilu.types import Action


def confusion_rows(
    pairs: Iterable[tuple[str, str]], who: str, extra: Sequence[str] = ()
) -> list[str]:
    """Markdown rows for ``(expert label, answer)`` pairs, one row per label that occurs.

    ``extra`` names answer columns beyond the five actions (``"unparsed"``, say). The last
    column counts agreement within the row; the last line, over all pairs.
    """
    table = Counter(pairs)
    names = [a.name for a in Action]
    columns = [*names, *extra]
    rows = [
        f"| expert \\ {who} | " + " | ".join(columns) + " | agree |",
        "|---" * (len(columns) + 2) + "|",
    ]
    for label in names:
        counts = [table[label, column] for column in columns]
        if sum(counts):
            cells = " | ".join(str(n) for n in counts)
            rows.append(f"| {label} | {cells} | {table[label, label]} / {sum(counts)} |")
    agree = sum(table[name, name] for name in names)
    rows.append(f"agreement: {agree} / {sum(table.values())}")
    return rows
