"""Benchmark of ``study damping`` at scale: runs/s against workers (threads and a local Dask
cluster), the same study on an existing scheduler (identical file), and peak memory against runs.

Every measurement is a fresh ``python -m halfcar_opt study damping`` process (wall clock of the
whole command, its CPU time and peak RSS from ``wait4``, including its children: Dask workers,
gcc), with the 1-minute load average before and after. The reference is the one-thread run of
the same size in the same benchmark (ratios in the table). Writes
``benchmarks/results/scale.json`` and ``docs/figures/scaling.png``. From the repo root:

    python benchmarks/bench_scale.py                      # 10^5 and 10^6 runs
    python benchmarks/bench_scale.py --sizes 4000 --scheduler-sizes 4000 --memory 2000 --paths 4000

``--paths N`` also times, in this process, N runs of the same study through ``run_streamed`` by
each way of computing a chunk (the engine kernel's metrics mode and the CasADi Function) on 1
and 2 threads, side by side: wall, CPU (of this process) and whether the file is identical.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from halfcar_opt.bench.benchmark import machine_info  # noqa: E402
from halfcar_opt.plots.scaling import plot_scaling  # noqa: E402

#: The study: linear c over 300..10 000 N s/m x 2 speeds on the bump, RK4 h = 10 ms over 1.5 s
#: (151 grid points, one compiled Function for both speeds); runs = 2 x values.
SPEEDS = "7.5,10"
GRID = ["--speeds", SPEEDS, "--roads", "bump", "--dt", "0.01", "--duration", "1.5"]


def study_argv(runs: int, out: Path, *extra: str, with_json: bool = True) -> list[str]:
    """The command line of a study of ``runs`` runs writing ``out`` (.parquet streams) and, with
    ``with_json``, its JSON beside it (which lists every value: not for memory figures)."""
    values = f"300:10000:{runs // 2}"
    return [
        sys.executable,
        "-m",
        "halfcar_opt",
        "study",
        "damping",
        "--values",
        values,
        *GRID,
        "--out",
        str(out),
        *(["--json", str(out.with_suffix(".json"))] if with_json else []),
        *extra,
    ]


#: A small launcher between this process and the measured one: Linux counts a child's peak RSS
#: from its parent's size at fork (and keeps it across exec), and this process grows (a Dask client,
#: the Parquet files it compares), so the measured command is forked from a bare interpreter that
#: reports the command's own ``wait4`` figures on its last stderr line.
LAUNCHER = (
    "import os, subprocess, sys\n"
    "p = subprocess.Popen(sys.argv[1:])\n"
    "_, status, u = os.wait4(p.pid, 0)\n"
    "sys.stderr.write(f'\\n{os.waitstatus_to_exitcode(status)} {u.ru_utime + u.ru_stime} {u.ru_maxrss}\\n')\n"
)


def measure(argv: list[str], env: dict[str, str]) -> dict:
    """Run ``argv``; wall [s], CPU [s] (its own and its children's), peak RSS [MiB], load."""
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-S", "-c", LAUNCHER, *argv], cwd=ROOT, env=env, capture_output=True
    )
    wall = time.perf_counter() - t0
    err = proc.stderr.decode()
    code, cpu, maxrss = err.strip().splitlines()[-1].split()
    if int(code) != 0 or proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed:\n{proc.stdout.decode()}\n{err}")
    return {
        "wall_s": wall,
        "cpu_s": float(cpu),
        "peak_rss_mib": int(maxrss) / 1024,
        "load_before": load0,
        "load_after": os.getloadavg()[0],
        "stdout": proc.stdout.decode().strip().splitlines()[0],
    }


def run_config(runs: int, runner: str, workers: int, tmp: Path, env: dict, **kw) -> dict:
    extra = ["--runner", runner, "--workers", str(workers)]
    if kw.get("scheduler"):
        extra = ["--scheduler", kw["scheduler"]]
    out = (
        tmp / f"{len(list(tmp.iterdir()))}-{runner}-{workers}-{runs}{kw.get('suffix', '.parquet')}"
    )
    with_json = kw.get("with_json", True)
    m = measure(study_argv(runs, out, *extra, with_json=with_json), env)
    study_s = json.loads(out.with_suffix(".json").read_text())["elapsed_s"] if with_json else None
    row = {
        "runs": runs,
        "runner": kw.get("label", runner),
        "workers": workers,
        "mode": "streamed (Parquet)" if out.suffix == ".parquet" else "in memory (CSV)",
        "study_s": study_s,
        "runs_per_s": runs / m["wall_s"],
        "runs_per_s_study": runs / study_s if study_s else None,
        "file_bytes": out.stat().st_size,
        "file": str(out),
        **m,
    }
    print(
        f"{row['runner']:>10} x{workers} {runs:>9,} runs: {m['wall_s']:7.1f} s wall "
        f"({row['runs_per_s']:7.0f} runs/s; study alone {row['runs_per_s_study'] or 0:7.0f}), "
        f"CPU {m['cpu_s']:7.1f} s, peak RSS {m['peak_rss_mib']:6.0f} MiB, "
        f"load {m['load_before']:.1f}->{m['load_after']:.1f}",
        flush=True,
    )
    return row


def start_scheduler(workers: int, tmp: Path, env: dict) -> tuple[str, list[subprocess.Popen]]:
    """A Dask scheduler and ``workers`` one-thread workers as separate processes."""
    sched_file = tmp / "scheduler.json"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "cwd": ROOT, "env": env}
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
             "--port", "0", "--no-dashboard", "--scheduler-file", str(sched_file)],
            **quiet,
        )
    ]  # fmt: skip
    while not sched_file.exists():
        time.sleep(0.2)
    address = json.loads(sched_file.read_text())["address"]
    procs += [
        subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
             "--no-dashboard", "--no-nanny"],
            **quiet,
        )
        for _ in range(workers)
    ]  # fmt: skip
    from dask.distributed import Client

    with Client(address, timeout="30s") as client:
        client.wait_for_workers(workers, timeout=120)
    return address, procs


def compare_paths(runs: int, tmp: Path) -> list[dict]:
    """``runs`` runs of the study, kernel metrics mode against the CasADi Function, 1 and 2
    threads, in this process (the same inputs; the file of each path against its 1-thread one)."""
    import numpy as np
    import pyarrow.parquet as pq

    from halfcar_opt.engine.study_runner import ChunkRunner
    from halfcar_opt.optimize import sweep as sw

    speeds = tuple(float(v) for v in SPEEDS.split(","))
    study = sw.SweepSpec(
        "c", np.linspace(300, 10000, runs // 2), speeds, ("bump",), dt=0.01, t_end=1.5
    )
    warm = sw.SweepSpec("c", (1000.0,), speeds, ("bump",), dt=0.01, t_end=1.5)
    rows = []
    for native in (True, False):
        sw.NATIVE = native
        sw.run_streamed(warm, tmp / f"warm-{native}.parquet", ChunkRunner(), progress=False)
        ref = None
        for workers in (1, 2):
            out = tmp / f"paths-{native}-{workers}.parquet"
            load0 = os.getloadavg()[0]
            t0, c0 = time.perf_counter(), time.process_time()
            sw.run_streamed(study, out, ChunkRunner("threads", workers=workers), progress=False)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            table = pq.read_table(out)
            row = {
                "path": "kernel metrics mode" if native else "CasADi Function",
                "threads": workers,
                "runs": runs,
                "wall_s": wall,
                "cpu_s": cpu,
                "runs_per_s": runs / wall,
                "load_before": load0,
                "load_after": os.getloadavg()[0],
                "identical_to_1_thread": None if ref is None else table.equals(ref),
            }
            ref = table if ref is None else ref
            rows.append(row)
            print(
                f"{row['path']:>20} x{workers} {runs:,} runs: {wall:6.2f} s wall "
                f"({row['runs_per_s']:7.0f} runs/s), CPU {cpu:6.2f} s, "
                f"load {load0:.1f}->{row['load_after']:.1f}, identical: {row['identical_to_1_thread']}",
                flush=True,
            )
    sw.NATIVE = True
    return rows


def identical(a: str, b: str) -> bool:
    import pyarrow.parquet as pq

    return pq.read_table(a).equals(pq.read_table(b))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--sizes",
        default="100000,1000000",
        help="sizes on every runner; empty: keep the speed rows of --json, measure memory only",
    )
    ap.add_argument("--scheduler-sizes", default="100000", help="sizes on an existing scheduler")
    ap.add_argument(
        "--memory",
        default="10000,100000,1000000",
        help="sizes for peak memory: streamed, and in memory (CSV) up to 100,000",
    )
    ap.add_argument(
        "--paths",
        type=int,
        default=100_000,
        help="runs of the in-process kernel-vs-CasADi comparison (0: none)",
    )
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "scale.json"))
    ap.add_argument("--figure", default=str(ROOT / "docs" / "figures" / "scaling.png"))
    args = ap.parse_args()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    env.setdefault("HALFCAR_OPT_CACHE", str(Path.home() / ".cache" / "halfcar_opt"))
    sizes = [int(s) for s in args.sizes.split(",") if s]
    on_scheduler = {int(s) for s in args.scheduler_sizes.split(",") if s}
    t_start = time.perf_counter()
    speed, memory, paths = [], [], []
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as tmpdir:
        tmp = Path(tmpdir)
        run_config(2000, "threads", 1, tmp, env)  # compile (cached) before any timing
        for runs in sizes:
            rows = [
                run_config(runs, runner, workers, tmp, env)
                for runner, workers in (("threads", 1), ("threads", 2), ("dask", 1), ("dask", 2))
            ]
            for row in rows[1:]:
                row["identical_to_threads_1"] = identical(row["file"], rows[0]["file"])
            if runs in on_scheduler:
                address, procs = start_scheduler(2, tmp, env)
                try:
                    row = run_config(
                        runs, "dask", 2, tmp, env, scheduler=address, label="scheduler"
                    )
                finally:
                    for p in procs[::-1]:
                        p.terminate()
                        p.wait(timeout=30)
                row["identical_to_threads_1"] = identical(row["file"], rows[0]["file"])
                rows.append(row)
            print(
                "identical to the 1-thread file:", [r.get("identical_to_threads_1") for r in rows]
            )
            for r in rows:
                os.unlink(r["file"])
            speed += rows
        if not sizes and Path(args.json).exists():
            speed = json.loads(Path(args.json).read_text())["speed"]
        for runs in sorted(int(s) for s in args.memory.split(",") if s):
            for suffix in (".parquet", ".csv") if runs <= 100_000 else (".parquet",):
                row = run_config(runs, "threads", 2, tmp, env, suffix=suffix, with_json=False)
                os.unlink(row["file"])
                memory.append(row)
        if args.paths:  # last: a child's peak RSS starts at this process's, which this grows
            paths = compare_paths(args.paths, tmp)
    for rows in (speed, memory):
        for r in rows:
            r.pop("file", None)
    base = {r["runs"]: r for r in speed if r["runner"] == "threads" and r["workers"] == 1}
    for r in speed:
        r.pop("file", None)
        if r["runs"] in base:
            r["speedup_vs_1_thread"] = r["runs_per_s"] / base[r["runs"]]["runs_per_s"]
    loads = [x for r in speed + memory + paths for x in (r["load_before"], r["load_after"])]
    result = {
        "benchmark": "study damping at scale (benchmarks/bench_scale.py)",
        "study": "c 300..10000 N s/m x speeds " + SPEEDS + " m/s x bump, RK4 h = 0.01 s, 1.5 s",
        "command": " ".join(["python -m halfcar_opt study damping --values 300:10000:N/2", *GRID]),
        "machine": machine_info(),
        "load_average_range": [min(loads), max(loads)],
        "speed": speed,
        "memory": memory,
        "paths": paths,
        "total_s": time.perf_counter() - t_start,
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    plot_scaling(
        speed,
        memory,
        args.figure,
        f"study damping, {result['study']}; {result['machine']['processor']}, "
        f"{result['machine']['cpus']} cores, load average {min(loads):.1f}-{max(loads):.1f}",
    )
    print(f"wrote {args.json} and {args.figure} ({result['total_s']:.0f} s)")


if __name__ == "__main__":
    main()
