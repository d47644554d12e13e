"""`LLMClientPool`: one client per key, shared until its owner closes the pool."""

from __future__ import annotations

import threading

import pytest

from dilu.llm.pool import LLMClientPool
from dilu.llm.scripted import ScriptedLLM


class Counted(ScriptedLLM):
    """A scripted client that counts its closes."""

    def __init__(self) -> None:
        super().__init__(["x"], cycle=True)
        self.closes = 0

    def close(self) -> None:
        self.closes += 1


def test_one_client_per_key_made_once_even_under_threads() -> None:
    made: list[Counted] = []

    def make() -> Counted:
        made.append(Counted())
        return made[-1]

    pool = LLMClientPool()
    got: list[object] = []
    threads = [threading.Thread(target=lambda: got.append(pool.get("a", make))) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(made) == 1 and all(c is made[0] for c in got)
    assert pool.get("b", make) is not made[0] and len(pool) == 2
    assert pool.shares(made[0]) and not pool.shares(Counted())


def test_closing_the_pool_closes_each_client_once_and_refuses_more() -> None:
    pool = LLMClientPool()
    with pool:
        a = pool.get("a", Counted)
        b = pool.get("b", Counted)
    pool.close()
    assert isinstance(a, Counted) and isinstance(b, Counted)
    assert (a.closes, b.closes) == (1, 1) and len(pool) == 0
    with pytest.raises(RuntimeError, match="closed"):
        pool.get("a", Counted)
