"""Is generation compute-bound, or does llama-cpp-python's sampling loop add to it?

After the same 900-token prompt, 88 greedy tokens are generated through
``Llama.create_completion`` and through a bare loop of ``eval`` and ``numpy.argmax`` on the
logits; the times are printed side by side (the default model, two threads). Then the
cost of evaluating a batch of k tokens after the prompt, with the logits of every token
(what checking k drafted tokens needs, as speculative or prompt-lookup decoding would)
and with the last token's only.

Run:
    PYTHONPATH=src python -m benchmarks.generation_overhead
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--prompt-tokens", type=int, default=900)
    ap.add_argument("--tokens", type=int, default=88)
    args = ap.parse_args(argv)

    import llama_cpp

    from dilu.llm.models import resolve_model_path

    llama = llama_cpp.Llama(
        model_path=str(resolve_model_path(None)),
        n_ctx=4096,
        n_threads=args.threads,
        n_threads_batch=args.threads,
        verbose=False,
    )
    text = "Vehicle 12 is 34 m ahead in lane 2 at 21.5 m/s, accelerating 0.3 m/s2. " * 60
    prompt = llama.tokenize(text.encode())[: args.prompt_tokens]
    for attempt in (1, 2):
        llama.reset()
        llama.eval(prompt)
        t = time.perf_counter()
        out = llama.create_completion(
            prompt=prompt, max_tokens=args.tokens, temperature=0.0, repeat_penalty=1.0
        )
        n = out["usage"]["completion_tokens"]
        print(f"create_completion, try {attempt}: {time.perf_counter() - t:.2f} s, {n} tokens")
    llama.reset()
    llama.eval(prompt)
    t = time.perf_counter()
    for _ in range(args.tokens):
        logits = np.ctypeslib.as_array(llama._ctx.get_logits_ith(-1), shape=(llama.n_vocab(),))
        llama.eval([int(np.argmax(logits))])
    print(f"eval + argmax loop: {time.perf_counter() - t:.2f} s, {args.tokens} tokens")
    ctx, n_vocab = llama._ctx, llama.n_vocab()
    llama.reset()
    llama.eval(prompt)
    n = llama.n_tokens
    for k in (1, 2, 4, 8, 16):
        best = {}
        for all_logits in (True, False):
            times = []
            for _ in range(5):
                llama.n_tokens = n
                ctx.kv_cache_seq_rm(-1, n, -1)
                t = time.perf_counter()
                llama._batch.set_batch(batch=prompt[:k], n_past=n, logits_all=all_logits)
                ctx.decode(llama._batch)
                if all_logits:
                    rows = np.ctypeslib.as_array(ctx.get_logits(), shape=(k * n_vocab,))
                    rows.reshape(k, n_vocab).argmax(axis=1)
                times.append(time.perf_counter() - t)
            best[all_logits] = 1000 * min(times)
        print(
            f"batch of {k:2d} tokens: {best[True]:.1f} ms with every token's logits, "
            f"{best[False]:.1f} ms with the last one's"
        )
    llama.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
