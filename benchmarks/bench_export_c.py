"""RK4 steps per second of the exported C against the CasADi compiled path (also part of ``bench``).

Run: ``python benchmarks/bench_export_c.py``; writes a new ``benchmarks/results/export_c-<UTC time>.json``.  The
measurement lives in :mod:`halfcar_opt.bench.export_c_speed` so that ``python -m halfcar_opt bench``
reports it with every other figure.
"""

from halfcar_opt.bench.export_c_speed import main

if __name__ == "__main__":
    main()
