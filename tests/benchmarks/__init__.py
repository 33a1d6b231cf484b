"""Tests of the benchmark harness (grids, throughput, probes) and the prototype edge kernel: make test-benchmarks."""
