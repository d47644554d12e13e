"""How a distilled student's decisions compare with the expert's labels, action by action.

A student can agree with the teacher on most scenes and still never choose some actions
(the round-2 student almost never changes lanes). This asks the student (the packaged
base model with a GGUF adapter, through llama.cpp, greedy, as it drives) the questions of
a dataset split and prints the confusion table: for each expert label, what the student
answered. Samples are taken evenly over the split, or only those with the labels given.

    .venv/bin/python -m benchmarks.student_confusion runs/ds-r3 --split validation \
        --lora smollm2-135m-driver-r2 --limit 100
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchmarks.confusion import confusion_rows
from dilu.decode import FinalLineDecoder
from dilu.distill import read_samples
from dilu.llm.llama_cpp import LlamaCppClient
from dilu.types import Action, GenerationSettings


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path, help="a dataset folder (dilu distill dataset)")
    parser.add_argument("--split", choices=["train", "validation"], default="validation")
    parser.add_argument("--base", default="smollm2-135m")
    parser.add_argument("--lora", required=True, help="a GGUF adapter or a distilled model name")
    parser.add_argument("--labels", nargs="*", default=None, help="only samples with these labels")
    parser.add_argument("--limit", type=int, default=100)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)

    samples = read_samples(args.dataset, args.split)
    if args.labels:
        wanted = {Action[name.upper()] for name in args.labels}
        samples = [s for s in samples if s.action in wanted]
    stride = max(1, len(samples) // max(1, args.limit))
    samples = samples[::stride][: args.limit]
    # A file is an adapter on --base; a distilled model's name brings its own base and adapter.
    model, lora = (args.base, args.lora) if Path(args.lora).is_file() else (args.lora, None)
    client = LlamaCppClient(model, lora=lora, n_threads=args.threads, max_tokens=48)
    greedy = GenerationSettings(temperature=0.0)
    decoder = FinalLineDecoder()
    answers: list[tuple[str, str]] = []
    try:
        for sample in samples:
            text = client.complete(sample.messages, greedy).text
            answer = decoder.parse(text, sample.available)
            answers.append((sample.action.name, answer.name if answer is not None else "unparsed"))
    finally:
        client.close()
    print(f"{len(samples)} samples of {args.dataset} ({args.split}), student {args.lora}")
    print("\n".join(confusion_rows(answers, "student", extra=["unparsed"])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
