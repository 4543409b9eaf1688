"""Benchmark suites: task lists and splits, env factories."""
