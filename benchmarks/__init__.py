"""The benchmarks: each pipeline stage against a plain single-process baseline, as ratios measured in
one run. ``python -m benchmarks`` runs them all into ``benchmarks/results.md`` (see docs/performance.md);
each ``benchmarks/bench_*.py`` also runs on its own. ``benchmarks/gpu.sh`` is the GPU path."""
