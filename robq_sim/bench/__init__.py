"""Benchmarks behind ``robq-sim bench`` (speed goals live here, never in a timed test).

- :mod:`robq_sim.bench.timing`: per-step latency of the Theorem-1 backends and the
  filter, and the fast / oracle agreement;
- :mod:`robq_sim.bench.instances`: the random Theorem-1 instances the agreement sweep,
  the n-sweep and the agreement tests draw;
- :mod:`robq_sim.bench.containment`: does the true state stay in the filter's ellipsoid
  over many seeded in-bound runs (on a Dask cluster).

The package itself imports nothing (the timing module imports cvxpy).
"""

__all__: list[str] = []
