"""Metrics: pure functions on arrays, each also registered as a :class:`benchmark.metrics.base.Metric`."""
