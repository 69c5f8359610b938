"""The benchmarks: run each from the repository root as ``python -m bench.bench_X``
(``--help`` for its settings); results go to docs/benchmarks.md."""
