"""`python -m benchmarks`: the benchmark run (benchmarks/run.py)."""
from benchmarks.run import main

main()
