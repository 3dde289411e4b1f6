"""Test helpers shipped with the package, shared by ``tests/`` and ``benchmarks/``.

``benchmarks/`` must not import from ``tests/`` (docs/development.md: the package is the
only code folder the two share), so the code both need lives here:

* :mod:`cmmvision.testing.fuzz`: the differential fuzzer of the guard (random
  I++ programs near the demo cell, played through the guard in front of the
  virtual CMM, each refusal judged by the virtual CMM alone);
* :mod:`cmmvision.testing.obstacle_scenes`: boxes and probes with known truth and
  the ideal conservative volume of a box, for the unknown-obstacle tests and
  ``benchmarks/bench_obstacles.py``.

Nothing else in :mod:`cmmvision` imports this package, and it needs no test
dependency: the random choices come from a :class:`~cmmvision.testing.fuzz.Source`
(a numpy generator in the benchmark, hypothesis draws in the test suite).
"""
