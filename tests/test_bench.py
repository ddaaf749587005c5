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


def test_registry_ratios_targets_and_missing_modules(monkeypatch):
    """A registered case gets ratios against the same-run baseline only when it reaches its
    accuracy, a target verdict, and a listed module that does not exist is skipped."""
    import pytest

    from halfcar_opt.bench import cases

    monkeypatch.setattr(cases, "CASES", {})
    monkeypatch.setattr(cases, "CASE_MODULES", ("halfcar_opt.bench.no_such_module",))
    fast = cases.register(
        cases.Case("fast", "fast", "a test", lambda ctx: {"seconds": 0.5, "cpu_seconds": 0.25},
                   target_s=1.0, vs_baseline=True)
    )  # fmt: skip
    with pytest.raises(ValueError, match="twice"):
        cases.register(fast)
    assert cases.load_cases() == {"fast": fast}
    ctx = cases.Context(1, lambda _: None, baseline={"seconds": 10.0, "cpu_seconds": 5.0})
    entry = cases.run_case(fast, ctx)
    assert entry["speedup"] == 20.0 and entry["speedup_cpu"] == 20.0 and entry["meets_target"]
    inaccurate = cases.Case(
        "slow", "slow", "a test",
        lambda ctx: {"seconds": 0.5, "cpu_seconds": 0.5, "reaches_baseline_accuracy": False},
        target_s=1.0, vs_baseline=True,
    )  # fmt: skip
    entry = cases.run_case(inaccurate, ctx)
    assert entry["speedup"] is None and entry["meets_target"] is False


def test_results_are_never_overwritten(tmp_path):
    from halfcar_opt.bench.cases import results_path

    first = results_path(tmp_path)
    first.write_text("{}")
    second = results_path(tmp_path)
    assert second != first and not second.exists() and second.name.startswith("bench-")
