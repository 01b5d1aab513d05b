"""Benchmarks, run as ``riskmap bench NAME``: medians and ratios against a baseline measured in the same process."""
