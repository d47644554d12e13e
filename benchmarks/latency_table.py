"""One table row per `decision_latency.py` output: the variants side by side.

Each JSON written by ``decision_latency.py --out`` holds its per-decision timings; this
prints, per file, the decisions, prompt tokens, tokens reused, LLM prompt processing and
generation, and the whole decision with and without the environment step (medians, and
p95 for the whole decision), and, where the file has them, how many choices were the
teacher's and how many passed the safety guard's test.

Run:
    python -m benchmarks.latency_table results/latency/*.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("files", type=Path, nargs="+", help="decision_latency.py --out files")
    args = ap.parse_args(argv)
    print(
        "| run | decisions | prompt tokens | reused | LLM prompt | LLM generation (tokens) "
        "| whole decision median / p95 | env step | + env step (median) "
        "| teacher's choice / guard-safe |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for path in args.files:
        data = json.loads(path.read_text())
        rows, summary = data["decisions"], data["summary"]
        if not rows:
            continue

        def med(key, rows=rows):
            return statistics.median(r[key] for r in rows)

        whole = [r["decision"] for r in rows]
        choices = (
            f"{summary['as_teacher']} / {summary['guard_safe']}" if "as_teacher" in summary else "-"
        )
        print(
            f"| {path.stem} | {len(rows)} | {med('prompt_tokens'):.0f} | "
            f"{med('cached_tokens'):.0f} | {med('llm_prompt'):.2f} s | "
            f"{med('llm_generate'):.2f} s ({med('completion_tokens'):.0f}) | "
            f"{statistics.median(whole):.2f} / {np.percentile(whole, 95):.1f} s | "
            f"{med('env_step') * 1000:.0f} ms | "
            f"{statistics.median(r['decision'] + r['env_step'] for r in rows):.2f} s | {choices} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
