"""Benchmarks (`spot-pipeline bench …`): JSON results, not timed tests."""
