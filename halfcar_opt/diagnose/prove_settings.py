"""What a ``prove`` run simulates (light: the command line reads the defaults without loading
CasADi).  See :mod:`halfcar_opt.diagnose.prove` and docs/prove.md."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Settings:
    """What a prove run simulates.  Sizes in multiples of the sensor noise (see :class:`Case`).

    ``seeds``: records per ladder rung and effect (each its own road and noise);
    ``candidates``: the effects ``diagnose`` tries (empty: the whole registry)."""

    duration: float = 8.0
    fs: float = 200.0
    seed: int = 7
    clean: int = 12
    ladder: tuple[float, ...] = (1.0, 3.0)
    seeds: int = 1
    pairs: int = 3
    forms: bool = True
    extras: bool = True
    only: tuple[str, ...] = ()
    candidates: tuple[str, ...] = ()


#: The default run (docs/prove.md: 65 records).  Clean and ladder records are cheap (a clean
#: diagnosis stops at the noise; a small effect rarely takes a second round), the pairs, other
#: forms and detuned records are not: the plan keeps every group and adds cheap records.
DEFAULT = Settings()
#: ``--quick``: the machinery on a few short records (a clean one, one effect, a pair), with
#: four candidates instead of the registry (the smoke test of the command, not a rate).
QUICK = Settings(
    duration=5.0, fs=100.0, clean=1, ladder=(), pairs=1, forms=False, extras=False,
    only=("coulomb_friction",),
    candidates=("coulomb_friction", "sensor_offset", "hysteresis", "bump_stop"),
)  # fmt: skip
