"""Mutation check (issue 16 item 5): hand-chosen sign and constant flips the test suite must catch.

Each mutant is (file, exact original snippet, mutated snippet, tests to run, why it matters).  For
each one the working tree (tracked and untracked, not ignored files) is copied into a temporary
folder, the snippet is replaced (it must occur exactly once), ``generated/`` is regenerated in the
copy when ``derive/`` is mutated, and the named tests run there with ``pytest -x -q`` under a
per-mutant timeout and a fresh ``HALFCAR_OPT_CACHE``.  A mutant is caught when the tests fail.
The real worktree is never written to (its ``git status`` and ``git diff`` are compared before and after).

    python benchmarks/mutation.py                  # every mutant, writes benchmarks/results/mutation.json
    python benchmarks/mutation.py --only rk4 roads # mutants whose name contains one of the words
    python benchmarks/mutation.py --list           # the mutant table, nothing run

Results and the table: docs/testing.md.  Not part of the default test run (minutes, not seconds).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULT = ROOT / "benchmarks" / "results" / "mutation.json"
TIMEOUT_S = 240.0


@dataclass(frozen=True)
class Mutant:
    """One source change the tests must notice."""

    name: str
    file: str
    original: str
    mutated: str
    tests: tuple[str, ...]
    why: str


DERIV = "tests/test_derivation.py"
SIM = "tests/test_simulation.py"
NATIVE = "tests/test_native.py"
EXPORT = "tests/test_export_c.py"

MUTANTS: list[Mutant] = [
    # --- derivation (derive/lagrange.py, derive/elements.py) ---
    Mutant(
        "lagrange: virtual work sign",
        "derive/lagrange.py",
        "gen_forces[i] += e.kind.virtual_work_sign * force * sp.diff(d, qi)",
        "gen_forces[i] -= e.kind.virtual_work_sign * force * sp.diff(d, qi)",
        (f"{DERIV}::test_rhs_equals_hand_derivation",),
        "every damper and tyre would push the wrong way",
    ),
    Mutant(
        "lagrange: translational kinetic energy 1/2",
        "derive/lagrange.py",
        "kinetic += body.mass * kin.dt(body.z) ** 2 / 2",
        "kinetic += body.mass * kin.dt(body.z) ** 2",
        (f"{DERIV}::test_rhs_equals_hand_derivation",),
        "the mass matrix would be twice the masses",
    ),
    Mutant(
        "lagrange: rotational kinetic energy 1/2",
        "derive/lagrange.py",
        "kinetic += rot.inertia * kin.dt(rot.angle) ** 2 / 2",
        "kinetic += rot.inertia * kin.dt(rot.angle) ** 2 / 4",
        (f"{DERIV}::test_rhs_equals_hand_derivation",),
        "the pitch inertia would be halved",
    ),
    Mutant(
        "lagrange: gravity sign",
        "derive/lagrange.py",
        "potential += body.mass * spec.gravity * body.z",
        "potential -= body.mass * spec.gravity * body.z",
        (
            f"{DERIV}::test_halfcar_static_tyre_loads_by_hand",
            f"{DERIV}::test_quartercar_equilibrium_by_hand",
        ),
        "the car would sag upwards at rest",
    ),
    Mutant(
        "lagrange: spring potential sign",
        "derive/lagrange.py",
        "potential += sp.integrate(e.force.subs(local_d, s), (s, 0, d))",
        "potential -= sp.integrate(e.force.subs(local_d, s), (s, 0, d))",
        (f"{DERIV}::test_rhs_equals_hand_derivation",),
        "springs stored in V would pull instead of push",
    ),
    Mutant(
        "lagrange: deflection convention",
        "derive/lagrange.py",
        "d = _height(spec, e.bottom) - _height(spec, e.top)",
        "d = _height(spec, e.top) - _height(spec, e.bottom)",
        (f"{DERIV}::test_port_kinematics_follow_the_deflection_convention",),
        "compression would read as extension in every damper law",
    ),
    Mutant(
        "elements: point-force virtual work sign",
        "derive/elements.py",
        "return -1 if self.two_point else 1",
        "return -1 if self.two_point else -1",
        (
            "tests/test_free_coordinates.py::test_stage_matches_scipy_integration_of_the_hand_written_equation",
        ),
        "a point force ('force' element) would push down instead of up",
    ),
    # --- backends ---
    Mutant(
        "C backend: square printed as a sum",
        "derive/backends/c.py",
        'return "*".join([base] * int(expr.exp))',
        'return "+".join([base] * int(expr.exp))',
        ("tests/test_generate.py::test_c_agrees_with_python",),
        "x**2 in generated C would become x+x",
    ),
    Mutant(
        "C backend: reciprocal printed as a product",
        "derive/backends/c.py",
        'return f"1.0/{self.parenthesize(expr.base, 100)}"',
        'return f"1.0*{self.parenthesize(expr.base, 100)}"',
        ("tests/test_generate.py::test_c_agrees_with_python",),
        "1/m in generated C would become m",
    ),
    Mutant(
        "C backend: late reciprocal",
        "derive/backends/c.py",
        '[f"(1.0/{self._print(f.base)})" for f in inverse]',
        '[f"(1.0*{self._print(f.base)})" for f in inverse]',
        ("tests/test_generate.py::test_c_agrees_with_python",),
        "force / mass on the late chain of the C rhs would multiply",
    ),
    Mutant(
        "Python backend: rational constant",
        "derive/backends/python.py",
        'return f"({expr.p}/{expr.q})"',
        'return f"({expr.q}/{expr.p})"',
        (
            f"{DERIV}::test_energy_is_kinetic_plus_potential_by_hand",
            f"{DERIV}::test_undamped_unforced_halfcar_conserves_energy",
        ),
        "every 1/2 in generated Python (energies) would print as 2",
    ),
    # --- integrators (CasADi RK4, compiled kernel, exported C) ---
    Mutant(
        "integrators: RK4 weights 2/6 -> 1/6, 3/6",
        "halfcar_opt/engine/integrators.py",
        "x + h / 6 * (ks[0] + 2 * ks[1] + 2 * ks[2] + ks[3])",
        "x + h / 6 * (ks[0] + 1 * ks[1] + 3 * ks[2] + ks[3])",
        (f"{SIM}::test_rk4_converges_at_order_four",),
        "weights still sum to 1 (consistent) but the order drops from 4",
    ),
    Mutant(
        "integrators: stage offset h/2 -> h",
        "halfcar_opt/engine/integrators.py",
        "((0.0, u0), (0.5, um), (0.5, um), (1.0, u1))",
        "((0.0, u0), (1.0, um), (0.5, um), (1.0, u1))",
        (f"{SIM}::test_rk4_converges_at_order_four",),
        "the second stage would sample the wrong point",
    ),
    Mutant(
        "integrators: last stage input at midpoint",
        "halfcar_opt/engine/integrators.py",
        "((0.0, u0), (0.5, um), (0.5, um), (1.0, u1))",
        "((0.0, u0), (0.5, um), (0.5, um), (1.0, um))",
        (
            f"{SIM}::test_rk4_converges_at_order_four",
            f"{SIM}::test_steady_state_matches_frequency_response",
        ),
        "the road would be sampled at t + h/2 instead of t + h in stage 4",
    ),
    Mutant(
        "native: RK4 weights",
        "halfcar_opt/engine/native.py",
        "(1 / 6, 1 / 3, 1 / 3, 1 / 6),",
        "(1 / 6, 1 / 6, 1 / 2, 1 / 6),",
        (f"{NATIVE}::test_kernel_equals_virtual_machine",),
        "the compiled kernel would drift from the CasADi RK4",
    ),
    Mutant(
        "native: stage offset h/2",
        "halfcar_opt/engine/native.py",
        "(1, (0.0, 0.5)), (2,",
        "(1, (0.0, 1.0)), (2,",
        (f"{NATIVE}::test_kernel_equals_virtual_machine",),
        "third stage at the wrong point in the compiled kernel",
    ),
    Mutant(
        "native: rear-wheel delay",
        "halfcar_opt/engine/native.py",
        'off = "off[r]" if where == "rear" else "0.0"',
        'off = "0.0" if where == "rear" else "off[r]"',
        (f"{NATIVE}::test_kernel_equals_virtual_machine",),
        "the compiled kernel would delay the front wheel instead of the rear",
    ),
    Mutant(
        "native: DP5 weight",
        "halfcar_opt/engine/native.py",
        "-2187 / 6784, 11 / 84),",
        "-2187 / 6784, 11 / 85),",
        (f"{NATIVE}::test_dp5_kernel_equals_independent_dp5",),
        "the compiled dp5 would not be Dormand-Prince's 5th-order formula",
    ),
    Mutant(
        "export C: RK4 weights in sim.c.in",
        "halfcar_opt/export_c/templates/sim.c.in",
        "h / 6 * (k1[i] + 2 * k2[i] + 2 * k3[i]) + h / 6 * k4[i]",
        "h / 6 * (k1[i] + 1 * k2[i] + 3 * k3[i]) + h / 6 * k4[i]",
        (f"{EXPORT}::test_make_builds_strict_and_matches_python_rk4",),
        "the exported C integrator would not be the documented RK4",
    ),
    Mutant(
        "export C: last stage input",
        "halfcar_opt/export_c/templates/sim.c.in",
        "closed_loop_rhs_in_sim(xs, u1, p, k4);",
        "closed_loop_rhs_in_sim(xs, umid, p, k4);",
        (f"{EXPORT}::test_make_builds_strict_and_matches_python_rk4",),
        "the exported C would sample the road at the wrong time",
    ),
    # --- damper laws ---
    Mutant(
        "dampers: polynomial coefficient order",
        "halfcar_opt/engine/dampers.py",
        "terms, power = terms[::-1], v",
        "terms, power = terms, v",
        ("tests/test_dampers.py::test_paper_preset_is_seed_table_2",),
        "coefficients are highest power first (numpy.polyval); reversed gives another law",
    ),
    Mutant(
        "dampers: Estrin sign",
        "halfcar_opt/engine/dampers.py",
        "terms[i] + power * terms[i + 1] if i + 1 < len(terms)",
        "terms[i] - power * terms[i + 1] if i + 1 < len(terms)",
        ("tests/test_dampers.py::test_paper_preset_is_seed_table_2",),
        "odd terms would flip sign",
    ),
    Mutant(
        "dampers: extension slope above the range",
        "halfcar_opt/engine/dampers.py",
        "f = f + float(self._formula_slope(np.asarray(hi))) * fmax(v - hi, 0.0)",
        "f = f + float(self._formula_slope(np.asarray(lo))) * fmax(v - hi, 0.0)",
        ("tests/test_dampers.py",),
        "the linear extension above the range would use the slope at the other end",
    ),
    Mutant(
        "dampers: extension below the range",
        "halfcar_opt/engine/dampers.py",
        "* fmin(v - lo, 0.0)",
        "* fmax(v - lo, 0.0)",
        ("tests/test_dampers.py",),
        "the extension below the range would act inside the range",
    ),
    # --- roads ---
    Mutant(
        "roads: bump width = 2 sigma",
        "halfcar_opt/engine/roads.py",
        "return (self.bump_width / 2.0) ** 2",
        "return (self.bump_width / 4.0) ** 2",
        ("tests/test_roads.py",),
        "the bump would be half as wide as documented",
    ),
    Mutant(
        "roads: rear-wheel delay sign",
        "halfcar_opt/engine/excitation.py",
        'x = speed * t - (wheelbase(self.model, p) if where == "rear" else 0)',
        'x = speed * t + (wheelbase(self.model, p) if where == "rear" else 0)',
        ("tests/test_roads.py::test_road_inputs_rear_delay",),
        "the rear wheel would meet the road before the front",
    ),
    Mutant(
        "roads: spatial frequency 2 pi",
        "halfcar_opt/engine/roads.py",
        "(2.0 * math.pi * self.frequencies).tolist()",
        "(math.pi * self.frequencies).tolist()",
        ("tests/test_roads.py",),
        "cycles/m read as rad/m: every resonance speed would move",
    ),
    Mutant(
        "roads: time rate = speed x slope",
        "halfcar_opt/engine/excitation.py",
        "out.append(speed * road.slope(x, lib) if rate else road.height(x, lib))",
        "out.append(road.slope(x, lib) if rate else road.height(x, lib))",
        ("tests/test_roads.py::test_road_rate_inputs_are_the_time_derivative",),
        "the road rate input (tyre damping) would miss the speed factor",
    ),
    # --- metrics ---
    Mutant(
        "metrics: RMS denominator",
        "halfcar_opt/engine/metrics.py",
        "return float(np.sqrt(np.mean(a**2)))",
        "return float(np.sqrt(np.sum(a**2) / (a.size + 1)))",
        ("tests/test_metrics.py",),
        "every RMS would be biased low",
    ),
    Mutant(
        "metrics: Wk low-pass gain",
        "halfcar_opt/engine/metrics.py",
        '([w["f2"] ** 2], [1.0, w["f2"] / _Q_BAND, w["f2"] ** 2])',
        '([w["f2"]], [1.0, w["f2"] / _Q_BAND, w["f2"] ** 2])',
        ("tests/test_metrics.py",),
        "the ISO 2631 weighting would lose its unit gain",
    ),
    # --- seed study ---
    Mutant(
        "study: headline percentage sign",
        "halfcar_opt/paper/study.py",
        "return float(100 * (pap - lin) / lin)",
        "return float(100 * (lin - pap) / lin)",
        ("tests/test_cli_simulate.py::test_paper_study_end_to_end",),
        "the seed study's -11.4 % would read +11.4 %",
    ),
    Mutant(
        "study: headline percentage denominator",
        "halfcar_opt/paper/study.py",
        "return float(100 * (pap - lin) / lin)",
        "return float(100 * (pap - lin) / pap)",
        ("tests/test_cli_simulate.py::test_paper_study_end_to_end",),
        "relative to the polynomial damper instead of the linear one",
    ),
    Mutant(
        "study: resonance speed pick",
        "halfcar_opt/paper/study.py",
        "return float(rows.speed_m_s.iloc[int(np.argmax(rows[channel].to_numpy()))])",
        "return float(rows.speed_m_s.iloc[int(np.argmin(rows[channel].to_numpy()))])",
        ("tests/test_cli_simulate.py::test_paper_study_end_to_end",),
        "the resonance would be the quietest speed",
    ),
    Mutant(
        "report: verdict of the displacement claim",
        "halfcar_opt/paper/report.py",
        "f\"{'yes' if f['disp_diff_at_resonance_pct'] < 0 else 'no'} |\"",
        "f\"{'yes' if f['disp_diff_at_resonance_pct'] > 0 else 'no'} |\"",
        ("tests/test_cli_simulate.py::test_paper_study_end_to_end",),
        "the report would answer 'no' to a claim its number supports",
    ),
]


def tree_files() -> list[str]:
    """Tracked and untracked (not ignored) files of the worktree, as in the working copy."""
    out = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        check=True,
    ).stdout.decode()
    return [f for f in out.split("\0") if f and (ROOT / f).is_file()]


def worktree_state() -> str:
    """``git status`` and ``git diff`` of the worktree: equal before and after when nothing was mutated."""
    return "".join(
        subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True).stdout
        for cmd in (["git", "status", "--porcelain"], ["git", "diff"])
    )


def copy_tree(dest: Path, files: list[str]) -> None:
    """Copy ``files`` of the worktree into ``dest`` (no .git: nothing there can touch the repo)."""
    for f in files:
        target = dest / f
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, target)


def apply(copy: Path, m: Mutant) -> None:
    """Replace the snippet in the copy; fail loudly unless it occurs exactly once."""
    path = copy / m.file
    text = path.read_text()
    n = text.count(m.original)
    if n != 1:
        raise SystemExit(
            f"mutant '{m.name}': snippet found {n} times in {m.file} (expected once):\n"
            f"  {m.original}"
        )
    path.write_text(text.replace(m.original, m.mutated))


def run_mutant(m: Mutant | None, files: list[str], tests: tuple[str, ...], work: Path) -> dict:
    """Copy, mutate, regenerate if needed, run the tests; returns the row of the table."""
    copy = Path(tempfile.mkdtemp(prefix="mut-", dir=work))
    cache = copy / ".mutation-cache"
    env = {
        **os.environ,
        "HALFCAR_OPT_CACHE": str(cache),
        "MPLBACKEND": "Agg",
        "PYTHONPATH": str(copy),
        "PYTHONDONTWRITEBYTECODE": "1",
    }
    start = time.perf_counter()
    try:
        copy_tree(copy, files)
        if m is not None:
            apply(copy, m)
        note = ""
        if m is not None and m.file.startswith("derive/"):
            gen = subprocess.run(
                [sys.executable, "-m", "halfcar_opt", "derive", "--out", "generated", "--force"],
                cwd=copy,
                env=env,
                capture_output=True,
                text=True,
                timeout=TIMEOUT_S,
            )
            if gen.returncode != 0:
                note = "derive failed: " + (gen.stderr.strip().splitlines() or ["?"])[-1][:120]
        if note:
            caught, status = True, note
        else:
            try:
                proc = subprocess.run(
                    [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
                    cwd=copy,
                    env=env,
                    capture_output=True,
                    text=True,
                    timeout=TIMEOUT_S,
                )
                caught = proc.returncode != 0
                tail = proc.stdout.strip().splitlines()
                status = tail[-1] if tail else proc.stderr.strip()[-120:]
            except subprocess.TimeoutExpired:
                caught, status = True, f"timeout after {TIMEOUT_S:.0f} s"
    finally:
        shutil.rmtree(copy, ignore_errors=True)
    return {
        "mutant": m.name if m else "baseline (no mutation)",
        "file": m.file if m else "",
        "tests": list(tests),
        "caught": caught,
        "status": status,
        "seconds": round(time.perf_counter() - start, 1),
        "why": m.why if m else "",
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--only", nargs="*", default=None, help="run mutants whose name contains a word"
    )
    ap.add_argument("--jobs", type=int, default=1, help="mutants run at once (default 1)")
    ap.add_argument("--list", action="store_true", help="print the mutants and exit")
    ap.add_argument(
        "--no-baseline", action="store_true", help="skip the unmutated run of every test used"
    )
    ap.add_argument(
        "--json", default=str(RESULT), help="result file (default benchmarks/results/mutation.json)"
    )
    args = ap.parse_args()
    chosen = [
        m for m in MUTANTS if not args.only or any(w.lower() in m.name.lower() for w in args.only)
    ]
    if args.list:
        for m in chosen:
            print(f"{m.name:48s} {m.file:42s} {' '.join(m.tests)}")
        return 0
    files, before = tree_files(), worktree_state()
    rows = []
    with tempfile.TemporaryDirectory(prefix="halfcar-mutation-") as tmp:
        work = Path(tmp)
        if not args.no_baseline:
            tests = tuple(dict.fromkeys(t for m in chosen for t in m.tests))
            base = run_mutant(None, files, tests, work)
            print(
                f"baseline: {'FAILS' if base['caught'] else 'passes'} ({base['status']}, {base['seconds']} s)",
                flush=True,
            )
            if base["caught"]:
                print(
                    "the unmutated tree fails the selected tests: fix that first", file=sys.stderr
                )
                return 1
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            futures = [pool.submit(run_mutant, m, files, m.tests, work) for m in chosen]
            for m, fut in zip(chosen, futures, strict=True):
                row = fut.result()
                rows.append(row)
                print(
                    f"{'caught  ' if row['caught'] else 'SURVIVED'} {row['seconds']:6.1f} s  {m.name}  "
                    f"[{row['status']}]",
                    flush=True,
                )
    clean = worktree_state() == before
    caught = sum(r["caught"] for r in rows)
    score = caught / len(rows) if rows else 0.0
    print(
        f"\nscore: {caught} of {len(rows)} mutants caught ({100 * score:.0f} %); "
        f"worktree untouched: {clean}"
    )
    commit = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    result = {
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "commit": commit,
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "cpus": os.cpu_count(),
        "jobs": args.jobs,
        "caught": caught,
        "mutants": len(rows),
        "score": round(score, 3),
        "worktree_untouched": clean,
        "rows": rows,
    }
    if args.only is None:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0 if clean else 1


if __name__ == "__main__":
    sys.exit(main())
