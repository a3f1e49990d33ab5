"""Memo: the small cache of built objects the geometry and the guide share."""

from __future__ import annotations

from kinopt.core.memo import Memo


def test_builds_once_and_drops_the_least_recently_used():
    memo: Memo[str, list[str]] = Memo(2)
    built: list[str] = []

    def build(key: str) -> list[str]:
        built.append(key)
        return [key]

    a = memo.get_or_build("a", lambda: build("a"))
    assert memo.get_or_build("a", lambda: build("a")) is a and built == ["a"]
    memo.get_or_build("b", lambda: build("b"))
    memo.get("a")  # a is now the most recently used
    memo.get_or_build("c", lambda: build("c"))  # so b goes
    assert "a" in memo and "c" in memo and "b" not in memo
    assert sorted(v[0] for v in memo.values()) == ["a", "c"]
    memo.clear()
    assert memo.get("a") is None and list(memo.values()) == []
