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


def test_bench_progress_counts_every_case(monkeypatch):
    """bench's progress bar: one step per case (and the baseline when a case is compared with it),
    all announced at the first step so the remaining time covers the whole run."""
    from halfcar_opt.bench import benchmark, cases

    def quick(ctx):
        return {"seconds": 0.1, "cpu_seconds": 0.1, "runs": [0.1], "load_average": [0.0, 0.0]}

    registry = {k: cases.Case(k, f"case {k}", "a test", quick) for k in ("a", "b", "c")}
    monkeypatch.setattr(benchmark, "load_cases", lambda: registry)
    steps = []

    class Recorder:
        def __init__(self, desc):
            steps.append(("open", desc))

        def __call__(self, text, planned=0):
            steps.append((text, planned))

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            steps.append(("close", 0))

    monkeypatch.setattr(benchmark, "Steps", Recorder)
    r = benchmark.run_benchmark(repeats=1, log=lambda _: None, only=["a", "c"])
    assert r["cases"] == ["a", "c"]
    assert steps == [("open", "bench"), ("case a", 2), ("case c", 0), ("close", 0)]
    monkeypatch.setitem(registry, "b", cases.Case("b", "case b", "x", quick, vs_baseline=True))
    monkeypatch.setattr(benchmark, "measure_baseline", lambda ctx: quick(ctx))
    steps.clear()
    benchmark.run_benchmark(repeats=1, log=lambda _: None)
    assert [s for s in steps if s[0] not in ("open", "close")] == [
        ("baseline", 4),
        ("case a", 0),
        ("case b", 0),
        ("case c", 0),
    ]


def test_progress_lines_go_to_stdout_above_the_bar(capsys):
    """Steps.write (bench's log): the line on stdout, the bar on its own stream, not interleaved."""
    import io

    from halfcar_opt.engine.progress import Steps

    bar_out = io.StringIO()
    with Steps("bench", delay=0, file=bar_out, tty_only=False) as step:
        step("case a", 2)
        step.write("  case a: 1.00 ms")
        step("case b")
    assert capsys.readouterr().out == "  case a: 1.00 ms\n"
    assert "2/2" in bar_out.getvalue() and "1.00 ms" not in bar_out.getvalue()


def test_bar_off_a_terminal_needs_no_tqdm(monkeypatch, capsys):
    """Off a terminal a bar is a silent counter: `derive --check` in CI needs no progress library,
    and a Steps log line still reaches stdout."""
    import io
    import sys

    import pytest

    from halfcar_opt.engine import progress

    monkeypatch.setitem(sys.modules, "tqdm", None)  # importing tqdm now fails
    with progress.bar(3, "derive", "spec", file=io.StringIO()) as b:
        b.update(2)
        assert (b.n, b.total) == (2, 3)
    with progress.Steps("bench", file=io.StringIO()) as steps:
        steps("case 1", planned=2)
        steps.write("case 1: 2.0 ms")
    assert capsys.readouterr().out == "case 1: 2.0 ms\n"
    with pytest.raises(ImportError):
        progress.bar(1, "x", file=io.StringIO(), tty_only=False)
