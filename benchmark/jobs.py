"""The child processes of a run: one per scene (:mod:`benchmark._worker`), launched, polled, killed, reaped.

A child's peak memory is its ``VmHWM`` (docs/BENCHMARK.md "Isolation"); a time-out kills its process group.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmark._worker import peak_rss_mb
from benchmark.results import failure
from benchmark.scoring import SceneInfo, Scoring, load_recon, score
from panoscan.dataset import read_json

__all__ = ["START_LIMIT_S", "Job", "child_env", "launch", "kill", "poll", "reap"]

#: Seconds a child may take to start (interpreter and imports) before it counts as failed to start.
START_LIMIT_S = 300.0


@dataclass
class Job:
    """One scene's child process: its files, its state and what it reported."""
    info: SceneInfo
    work: Path
    proc: subprocess.Popen | None = None
    log: Any = None
    launched: float = 0.0
    started: float | None = None  # time.time() when the child began building the method
    status: str | None = None
    rusage: Any = None
    returncode: int | None = None
    peak_mb: float | None = None  # the child's VmHWM, sampled while it runs

    @property
    def files(self) -> dict[str, Path]:
        """The job's files in the work folder, by kind."""
        sid = self.info.scene_id
        return {k: self.work / f"{sid}.{k}" for k in ("job.json", "result.json", "recon.npz", "started", "log")}


def child_env(threads: int | None) -> dict[str, str]:
    """The environment of a child: this interpreter's path, and the thread counts when set."""
    env = dict(os.environ)
    paths = [p for p in sys.path if p and Path(p).is_dir()]
    if env.get("PYTHONPATH"):
        paths.append(env["PYTHONPATH"])
    env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(paths))
    if threads is not None:
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
            env[var] = str(int(threads))
    return env


def launch(job: Job, method: dict[str, Any], ref: str, env: dict[str, str]) -> None:
    """Write the job file and start the child (in its own session, so a kill reaches its children)."""
    f = job.files
    spec = {"method": method["name"], "method_ref": ref, "config": method["config"],
            "scene_path": str(job.info.path.resolve()), "scene_id": job.info.scene_id,
            "pano_shape": list(job.info.pano_shape), "out_npz": str(f["recon.npz"]),
            "out_json": str(f["result.json"]), "started": str(f["started"])}
    f["job.json"].write_text(json.dumps(spec))
    job.log = open(f["log"], "wb")  # closed in reap
    job.launched = time.time()
    job.proc = subprocess.Popen([sys.executable, "-m", "benchmark._worker", str(f["job.json"])],
                                stdin=subprocess.DEVNULL, stdout=job.log, stderr=subprocess.STDOUT,
                                env=env, start_new_session=True)


def kill(job: Job) -> None:
    """Kill a child's process group and collect its exit status and resource usage."""
    if job.proc is None:
        return
    try:
        os.killpg(job.proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    try:
        _, status, ru = os.wait4(job.proc.pid, 0)
        job.rusage, job.returncode = ru, os.waitstatus_to_exitcode(status)
    except ChildProcessError:
        pass
    job.proc.returncode = job.returncode if job.returncode is not None else -9


def poll(job: Job, timeout_s: float | None) -> bool:
    """True when the job's child has ended (exited, or killed here for its time-out)."""
    if job.proc is None:
        return True
    pid, status, ru = os.wait4(job.proc.pid, os.WNOHANG)
    if pid:
        job.rusage, job.returncode = ru, os.waitstatus_to_exitcode(status)
        job.proc.returncode = job.returncode
        return True
    hwm = peak_rss_mb(job.proc.pid)
    if hwm is not None:
        job.peak_mb = max(job.peak_mb or 0.0, hwm)
    now = time.time()
    if job.started is None and job.files["started"].exists():
        try:
            job.started = float(job.files["started"].read_text() or now)
        except ValueError:
            job.started = now
    if job.started is not None and timeout_s is not None and now - job.started > timeout_s:
        kill(job)
        job.status = "timeout"
        return True
    if job.started is None and now - job.launched > START_LIMIT_S + (timeout_s or 0):
        kill(job)
        job.status = "no-start"
        return True
    return False


def tail(path: Path, lines: int = 20) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return ""
    return "\n".join(text.rstrip().splitlines()[-lines:])


def reap(job: Job, timeout_s: float | None, sc: Scoring) -> dict[str, Any]:
    """Turn an ended child into the scene's result record (scoring it when it succeeded)."""
    if job.log:
        job.log.close()
    f = job.files
    peak_mb = job.peak_mb  # the child's own report (below) is preferred when it finished
    if peak_mb is None and job.rusage is not None:
        peak_mb = job.rusage.ru_maxrss / 1024.0  # no /proc: includes the parent's size before exec
    wall = time.time() - job.launched
    common = {"scene": job.info.to_dict(), "peak_memory_mb": peak_mb,
              "timings": {"wall_s": wall}, "returncode": job.returncode}
    if job.status == "timeout":
        return failure("timeout", "Timeout", f"the method ran past the time-out of {timeout_s:g} s and was "
                        "killed", tail(f["log"]), **common)
    if job.status == "no-start":
        return failure("error", "WorkerStartError", f"the worker did not start within {START_LIMIT_S:g} s",
                        tail(f["log"]), **common)
    res = read_json(f["result.json"])
    if res is None:
        code = job.returncode
        why = f"killed by signal {-code}" if code is not None and code < 0 else f"exit status {code}"
        return failure("error", "WorkerCrashed", f"the worker process ended without a result ({why}; "
                        "out of memory or a crash in native code?)", tail(f["log"]), **common)
    if res.get("rss_end_mb") is not None:
        common["peak_memory_mb"] = max(float(res["rss_end_mb"]), peak_mb or 0.0)
    common["timings"].update({k: res[k] for k in ("setup_s", "end_to_end_s", "event_io_s") if k in res})
    common["timings"]["stages"] = res.get("stages", {})
    common["memory"] = {k: res[k] for k in ("rss_start_mb", "rss_method_mb", "rss_end_mb") if k in res}
    if res.get("status") != "ok":
        err = res.get("error") or {"type": "UnknownError", "message": "no error recorded", "traceback": ""}
        return failure("error", err["type"], err["message"], err.get("traceback", ""), **common)

    recon = load_recon(f["recon.npz"])
    scored = score(recon, job.info, sc, f["recon.npz"])
    common["timings"]["scoring_s"] = scored.pop("scoring_s")
    return {"status": "ok", "error": None, **scored, **common, "extra": res.get("extra", {})}
