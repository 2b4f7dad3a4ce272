"""Performance tooling for the door world and the closed loop.

`python -m benchmarks` (run.py) measures the sections below and writes a table per device into
BENCHMARKS.md; `benchmarks.report` renders saved runs; `benchmarks.profile_step` profiles one
control step's kernels; `benchmarks.latency_probe` compares batch-1 build variants, each in
its own process; `benchmarks/gpu.sh` runs any of them on a GPU host without internet.

Modules: config (BenchConfig, passed to every section), timing, workloads, one module per
section (physics, camera, mjc, fused, scale, latency, train, reference, breakdown), report.
"""
