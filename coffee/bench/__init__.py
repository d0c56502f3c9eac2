"""Benchmarks: ``python -m coffee.bench detector|descriptor|pipeline``."""
