"""The benchmark's honesty rule: a path that never reaches the baseline's accuracy is reported as such."""

from __future__ import annotations

from halfcar_opt.bench.benchmark import _pick


def test_path_without_a_setting_at_baseline_accuracy_is_not_given_a_ratio():
    errors = {"a": 3e-6, "b": 2e-6}
    picked = _pick(
        "x", [("a", "a"), ("b", "b")], lambda s: lambda: s, 1e-7, 2, errors.get, lambda _: None
    )
    assert picked["reaches_baseline_accuracy"] is False
    assert picked["setting"] == "b" and [e["setting"] for e in picked["tried"]] == ["a", "b"]


def test_cheapest_setting_at_baseline_accuracy_is_taken():
    errors = {"a": 3e-6, "b": 5e-8, "c": 1e-9}
    picked = _pick(
        "x", [(k, k) for k in "abc"], lambda s: lambda: s, 1e-7, 1, errors.get, lambda _: None
    )
    assert picked["reaches_baseline_accuracy"] is True and picked["setting"] == "b"
    assert len(picked["tried"]) == 2 and picked["seconds"] >= 0 and len(picked["runs"]) == 1
