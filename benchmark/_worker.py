"""The child process that runs one method on one scene: ``python -m benchmark._worker JOB.json``.

The harness starts one per scene so that a time-out can kill it and its peak memory is its own. The job
file names the method (with its ``module:attr`` target, so methods registered at run time resolve here
too), its configuration, the scene and where to write. The child writes ``started`` (a time stamp) just
before it builds the method, then the reconstruction (``.npz``) and a result JSON (status, timings, error
with the traceback's tail). It never scores: the parent does, so that metric code counts neither in the
method's time nor in its memory.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time
import traceback
from pathlib import Path
from typing import Any

TRACEBACK_LINES = 25


def error_record(exc: BaseException) -> dict[str, Any]:
    """Type, message and the last lines of the traceback of an exception (JSON-able)."""
    kind = type(exc)
    name = kind.__qualname__ if kind.__module__ == "builtins" else f"{kind.__module__}.{kind.__qualname__}"
    tb = "".join(traceback.format_exception(kind, exc, exc.__traceback__)).rstrip().splitlines()
    return {"type": name, "message": str(exc), "traceback": "\n".join(tb[-TRACEBACK_LINES:])}


def peak_rss_mb(pid: int | str = "self") -> float | None:
    """Peak resident memory (MiB) of a process since it started its program: ``VmHWM`` of /proc.

    ``ru_maxrss`` is not used where /proc is available: Linux carries it across ``execve``, so a child
    started from a big parent would report the parent's size.
    """
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    if pid == "self":
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    return None


def _maxrss_mb() -> float:
    return peak_rss_mb() or 0.0


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(data, indent=2, default=str))
    os.replace(tmp, path)


def run_job(job: dict[str, Any]) -> dict[str, Any]:
    """Run the job; returns the result record (also on failure: status ``error`` with the exception)."""
    import numpy as np

    from benchmark.api import Reconstruction, ReconstructionError, Scene, check_requires
    from panoscan import registry

    out: dict[str, Any] = {"status": "error", "rss_start_mb": _maxrss_mb()}
    method = None
    try:
        name, ref = job["method"], job["method_ref"]
        if name not in registry.names("methods") or registry.target("methods", name) != ref:
            registry.register("methods", name, ref, replace=True)
        cls = registry.get("methods", name)
        check_requires(tuple(getattr(cls, "requires", ()) or ()), f"method {name!r}")
        Path(job["started"]).write_text(repr(time.time()))

        t0 = time.perf_counter()
        method = cls(job["config"])
        method.setup()
        t1 = time.perf_counter()
        shape = (int(job["pano_shape"][0]), int(job["pano_shape"][1]))
        with Scene(job["scene_path"], pano_shape=shape, allow_gt_poses=bool(cls.uses_gt_poses),
                   scene_id=job["scene_id"], method_name=f"method {name!r}") as scene:
            recon = method.reconstruct(scene)
            if not isinstance(recon, Reconstruction):
                raise ReconstructionError(
                    f"method {name!r} returned {type(recon).__name__}, expected benchmark.Reconstruction")
            recon = recon.validated(shape)
            t2 = time.perf_counter()
            io_s = scene.event_io_s
        out["rss_method_mb"] = _maxrss_mb()
        stages = {**getattr(method, "stage_timings", {}), **recon.timings}
        arrays: dict[str, Any] = {"luma": recon.luma, "mask": recon.mask}
        if recon.trajectory is not None:
            arrays["traj_t_us"], arrays["traj_q"] = recon.trajectory
        npz = Path(job["out_npz"])
        with open(npz.with_name(npz.name + ".partial"), "wb") as fh:
            np.savez_compressed(fh, **arrays)  # kept with the results: rescoring needs no rerun
        os.replace(npz.with_name(npz.name + ".partial"), npz)
        json.dumps(recon.extra)  # fail here, recorded, if a method's extra is not JSON-able
        out.update(status="ok", setup_s=t1 - t0, end_to_end_s=t2 - t1, event_io_s=io_s, stages=stages,
                   extra=recon.extra, has_trajectory=recon.trajectory is not None)
    except Exception as exc:  # every failure of a method is a result, not a crash
        out["error"] = error_record(exc)
    finally:
        if method is not None:
            try:
                method.teardown()
            except Exception as exc:  # a failing teardown is recorded, not raised
                out.setdefault("teardown_error", error_record(exc))
    out["rss_end_mb"] = _maxrss_mb()
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point of the child process."""
    argv = sys.argv[1:] if argv is None else argv
    job_path = Path(argv[0])
    job = json.loads(job_path.read_text())
    result = run_job(job)
    _write_json(Path(job["out_json"]), result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
