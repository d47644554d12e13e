"""Raw llama.cpp speed of a packaged model on this machine: prompt and generated tokens per second.

Decision times measured on a shared machine are only comparable with the machine's speed at
the time. This prints the two numbers every other latency here is made of, for each thread
count asked: prompt processing (a fresh context, no cache) and greedy generation, each the
median of a few repeats. Run it next to a latency measurement to turn seconds into ratios.

Run from the repository root:
    python -m benchmarks.llama_speed --model smollm2-135m --threads 1 2
    python -m benchmarks.llama_speed --model gemma3-270m --threads 1
    python -m benchmarks.llama_speed --model smollm2-135m-driver-r9 --threads 2   # with its adapter
    python -m benchmarks.llama_speed --model smollm2-135m-driver-r9-q8 --threads 2  # merged
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Sequence


def measure(model: str, threads: int, prompt_tokens: int, generated: int, repeats: int, lora=None):
    """Median (prompt tok/s, generated tok/s) of `repeats` runs of one model at `threads`."""
    from llama_cpp import Llama

    from dilu.llm.models import resolve_model_files

    path, adapter = resolve_model_files(model)  # a distilled name brings its adapter
    adapter = lora or adapter
    llm = Llama(
        str(path),
        lora_path=str(adapter) if adapter else None,
        n_threads=threads,
        n_ctx=prompt_tokens + generated + 64,
        verbose=False,
    )
    text = "The left lane is free, the car ahead brakes and the gap closes. " * 64
    tokens = llm.tokenize(text.encode())[:prompt_tokens]
    prompt_rates, gen_rates = [], []
    for _ in range(repeats + 1):  # the first run warms up and is not counted
        llm.reset()
        start = time.perf_counter()
        llm.eval(tokens)
        prompt_s = time.perf_counter() - start
        start = time.perf_counter()
        for n, _token in enumerate(llm.generate(tokens, temp=0.0), start=1):
            if n == generated:
                break
        gen_s = time.perf_counter() - start
        prompt_rates.append(len(tokens) / prompt_s)
        gen_rates.append(generated / gen_s)
    llm.close()
    return statistics.median(prompt_rates[1:]), statistics.median(gen_rates[1:])


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--model", default="smollm2-135m", help="packaged or distilled model name, or GGUF path"
    )
    ap.add_argument("--lora", default=None, help="a GGUF LoRA adapter applied at load")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--prompt-tokens", type=int, default=256)
    ap.add_argument("--generated", type=int, default=48)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    print(f"| model | threads | prompt tok/s ({args.prompt_tokens}) | generated tok/s |")
    print("|---|---|---|---|")
    for threads in args.threads:
        prompt, gen = measure(
            args.model, threads, args.prompt_tokens, args.generated, args.repeats, args.lora
        )
        print(f"| {args.model} | {threads} | {prompt:.0f} | {gen:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
