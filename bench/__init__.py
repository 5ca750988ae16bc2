"""Benchmarks (``make bench``). Each ``bench/bench_*.py`` has ``main(argv) -> dict``."""
