"""Size and magnitude limits every command checks before it starts work (docs: README, "Limits").

A request beyond a limit is refused up front with a one-line error that names the option or
file, the value and the limit (for sizes: the number of samples and the memory it would take),
exit code 2 -- never minutes of silent work or an out-of-memory traceback.
"""

from __future__ import annotations

from halfcar_opt.errors import UserError

#: Output samples of one simulated run (time grid points): 2,000 s at the default 1 ms step.
MAX_SAMPLES_PER_RUN = 2_000_000
#: Runs of one ``study damping`` grid (values x speeds x roads) held in memory (CSV output,
#: plots, Pareto fronts).
MAX_SWEEP_RUNS = 100_000
#: Runs of one ``study damping`` grid streamed to Parquet (``--out FILE.parquet``). Memory does
#: not grow with the grid there (measured flat to 10^6 runs, docs/benchmarks.md), so the limit
#: is time and disk: 10^7 runs are about an hour at 3,000 runs/s and 0.45 GB of Parquet.
MAX_STREAMED_RUNS = 10_000_000
#: Size of a recording file read by ``fit model``, ``fit damper``, ``diagnose`` or a road CSV.
MAX_RECORDING_BYTES = 100 * 1024**2
#: Data rows of a recording.
MAX_RECORDING_ROWS = 1_000_000
#: Largest magnitude accepted for a number in a recording or a size-like option (SI units);
#: anything above is treated as corrupt data (1e300 overflows squares and sums).
MAX_ABS_VALUE = 1e12
#: Bytes per stored number (float64).
BYTES_PER_VALUE = 8


def human_bytes(n: float) -> str:
    """``n`` bytes as ``'745 GiB'``-style text."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} PiB"  # pragma: no cover


def check_samples(samples: float, values_per_sample: int, what: str) -> None:
    """Refuse a run of more than :data:`MAX_SAMPLES_PER_RUN` samples; ``what`` names the options."""
    if not samples <= MAX_SAMPLES_PER_RUN:  # also catches nan
        memory = samples * values_per_sample * BYTES_PER_VALUE
        raise UserError(
            f"{what} gives {samples:.4g} samples ({human_bytes(memory)} for "
            f"{values_per_sample} values per sample); the limit is "
            f"{MAX_SAMPLES_PER_RUN:,} samples per run (halfcar_opt.limits)"
        )


def check_runs(runs: int, what: str, streamed: bool = False) -> None:
    """Refuse a sweep of more than :data:`MAX_SWEEP_RUNS` runs in memory, or
    :data:`MAX_STREAMED_RUNS` streamed to Parquet."""
    if streamed and runs > MAX_STREAMED_RUNS:
        raise UserError(
            f"{what} asks for {runs:,} runs; the limit is {MAX_STREAMED_RUNS:,} runs per "
            "streamed study (halfcar_opt.limits); split the grid"
        )
    if not streamed and runs > MAX_SWEEP_RUNS:
        raise UserError(
            f"{what} asks for {runs:,} runs; the limit is {MAX_SWEEP_RUNS:,} runs per "
            f"study in memory (halfcar_opt.limits); stream them with --out FILE.parquet "
            f"(up to {MAX_STREAMED_RUNS:,}) or split the grid"
        )


def check_magnitude(value: float, what: str, unit: str = "") -> None:
    """Refuse a non-finite number or one above :data:`MAX_ABS_VALUE` in magnitude."""
    if not abs(value) <= MAX_ABS_VALUE:
        raise UserError(
            f"{what} = {value:g}{' ' + unit if unit else ''} is not a finite number of "
            f"magnitude <= {MAX_ABS_VALUE:g} (halfcar_opt.limits)"
        )
