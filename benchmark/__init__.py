"""The benchmark: the method API, the harness that runs methods over a split, the metrics."""

from benchmark.api import Method, Reconstruction, ReconstructionError, Scene, timer

__all__ = ["Method", "Scene", "Reconstruction", "ReconstructionError", "timer", "run_benchmark"]


def __getattr__(name: str):  # the harness is imported on first use only
    if name == "run_benchmark":
        from benchmark.harness import run_benchmark

        return run_benchmark
    raise AttributeError(f"module 'benchmark' has no attribute {name!r}")
