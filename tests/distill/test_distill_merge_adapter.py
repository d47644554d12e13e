"""A trained adapter merged into its base computes, in llama.cpp, what base plus adapter does."""

import numpy as np
import pytest

pytestmark = [pytest.mark.slow, pytest.mark.llama]


def _last_logits(model_path, lora=None):
    from llama_cpp import Llama

    llm = Llama(
        str(model_path),
        lora_path=str(lora) if lora else None,
        n_ctx=128,
        n_threads=1,
        verbose=False,
        logits_all=True,  # llama-cpp-python keeps no logits otherwise
    )
    try:
        tokens = llm.tokenize(b"Lane 2 of 4, 25.0 m/s. Ahead: 30 m, rel -3.0 m/s. Decide.")
        llm.eval(tokens)
        return np.array(llm.scores[llm.n_tokens - 1], dtype=np.float64)
    finally:
        llm.close()


@pytest.mark.parametrize(("outtype", "tolerance"), [("f32", 1e-3), ("q8_0", 5e-2)])
def test_the_merged_model_gives_the_logits_of_the_base_with_its_adapter(
    tmp_path, tiny_base, adapter, capsys, outtype, tolerance
):
    from dilu.cli import main

    out = tmp_path / f"merged-{outtype}.gguf"
    args = ["distill", "merge-adapter", str(adapter), str(out), "--base", str(tiny_base)]
    assert main([*args, "--outtype", outtype]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    with_adapter = _last_logits(tiny_base, adapter)
    merged = _last_logits(out)
    alone = _last_logits(tiny_base)
    assert np.abs(with_adapter - alone).max() > 10 * tolerance, "the adapter changes the logits"
    assert np.abs(merged - with_adapter).max() < tolerance
