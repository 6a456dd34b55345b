"""What runs in a batch worker process: set-up once, its identity, one job.

A worker process loads the model and chooses the Mitsuba variant once (:func:`set_up`),
renders one small image to start Dr.Jit's backend, and then runs job after job in the same
state, so kernels compiled for one photo are reused for the next.  Nothing is installed:
a worker without mitsuface (or with another version, model or variant) is refused by the
coordinator, which compares every worker's :func:`identity`.  Before any job is handed out,
:func:`probe` says whether this process can read the first job's inputs and write into the
batch folder (a worker that does not see the shared file system is refused).

While a job runs, its marker ``DIR/.mitsuface-batch/running/JOB.json`` says which process
(host, pid) runs it.  A marker found at the start of a job is left by an earlier attempt
whose worker died (Dask reschedules such a job by itself); it is returned with the result,
so the death is recorded.
"""
from __future__ import annotations

import errno
import hashlib
import json
import os
import platform
import signal
import socket
import tempfile
import threading
import time
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Sequence

from .. import __version__
from ..checks import ArgumentError, check_fit_inputs
from ..data import load_default_model
from ..fit.landmark_fit import default_camera_for_image
from ..io.errors import InputFileError
from ..io.formats import load_any_model
from ..model.synthesis import average_face
from ..params import Pose, RenderParameters
from ..results.run import fit_and_write, fit_schedule
from .jobs import job_document

__all__ = ["WorkerSetup", "set_up", "identity", "probe", "run_job", "code_digest", "STATE_DIR", "JOB_FAILED_INPUT"]

STATE_DIR = ".mitsuface-batch"
"""The batch folder's own state: the lock and the running markers."""
JOB_FAILED_INPUT = "input"
"""Failure kind of a job whose inputs are bad: recorded, not retried."""


@dataclass(frozen=True)
class WorkerSetup:
    """What every worker must hold: the model, the variant, the thread mode."""

    model: str | None = None
    variant: str = "auto"
    deterministic: bool = False


_STATE: dict[str, Any] = {}
_LOCK = threading.Lock()
"""One job at a time per process (a Dask worker with several threads runs them in turn)."""


def code_digest() -> str:
    """SHA-256 (first 16 hex digits) of the installed mitsuface package's Python files."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def set_up(setup: WorkerSetup) -> dict:
    """Load the model, choose the variant and warm Dr.Jit up, once per process; the identity."""
    with _LOCK:
        return _set_up(setup)


def _set_up(setup: WorkerSetup) -> dict:
    if _STATE.get("setup") == setup:
        return _STATE["identity"]
    if _STATE:
        raise RuntimeError(f"this worker process was set up for another batch ({_STATE['setup']}, not {setup}): "
                           "a process keeps one variant and thread mode; restart the workers (or use other ones) "
                           "for a batch with another model, variant or --deterministic")
    from ..render.variant import choose_variant, set_deterministic

    t0 = time.perf_counter()
    model = load_default_model() if setup.model in (None, "default") else load_any_model(setup.model)
    variant = choose_variant(setup.variant)
    if setup.deterministic:
        set_deterministic()
    _warm_up(model)
    ident = {"mitsuface": __version__, "code": code_digest(), "model_id": model.id, "variant": variant,
             "mitsuba": _version("mitsuba"), "drjit": _version("drjit"), "python": platform.python_version(),
             "host": socket.gethostname(), "pid": os.getpid(), "setup_s": round(time.perf_counter() - t0, 2)}
    _STATE.update(setup=setup, model=model, identity=ident)
    return ident


def _warm_up(model) -> None:
    """One small render: starts the JIT backend and compiles the renderer's first kernels."""
    import numpy as np

    from ..render.face_renderer import FaceRenderer, RenderSettings

    cam = default_camera_for_image(32, 32)
    r = FaceRenderer(model, cam, RenderSettings(renderer="phong", spp=1))
    rgb, _ = r.render_numpy(RenderParameters(average_face(model), Pose(0.0, 0.0, 0.0, (0.0, 0.0, -500.0)), cam,
                                             model_id=model.id))
    assert np.isfinite(rgb).all()


def identity() -> dict:
    """The identity of this (set-up) worker."""
    return dict(_STATE["identity"])


def probe(read: Sequence[str], write: str) -> dict:
    """What this process finds at a batch's paths, before any job is handed out.

    Args:
        read: files the jobs read (absolute paths): each is opened and its first byte read.
        write: the batch folder: a temporary file is made in it and removed.
    Returns:
        ``{"host", "pid", "problems": [{"path", "access": "read" | "write", "found"}]}``, with
        ``found`` e.g. "no such file", "permission denied", "a read-only file system".
    """
    problems = [{"path": p, "access": "read", "found": f} for p in read if (f := _read_problem(p))]
    found = _write_problem(write)
    if found:
        problems.append({"path": write, "access": "write", "found": found})
    return {"host": socket.gethostname(), "pid": os.getpid(), "problems": problems}


def _read_problem(path: str) -> str | None:
    try:
        with open(path, "rb") as f:
            f.read(1)
    except OSError as e:
        return _found(e, "file")
    return None


def _write_problem(folder: str) -> str | None:
    try:
        fd, name = tempfile.mkstemp(prefix=f".mitsuface-probe-{os.getpid()}-", dir=folder)
    except OSError as e:
        return _found(e, "folder")
    os.close(fd)
    os.unlink(name)
    return None


def _found(e: OSError, kind: str) -> str:
    if isinstance(e, FileNotFoundError):
        return f"no such {kind}"
    if isinstance(e, PermissionError):
        return "permission denied"
    if isinstance(e, IsADirectoryError):
        return "a folder"
    if isinstance(e, NotADirectoryError):
        return "a file, not a folder" if kind == "folder" else "a path through a file"
    if e.errno == errno.EROFS:
        return "a read-only file system"
    return e.strerror or str(e)


def ignore_interrupts() -> None:
    """Local pool workers leave Ctrl-C to the coordinator (which stops them with SIGTERM)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def on_term(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        _STATE["stopping"] = True
        raise SystemExit(143)  # unwinds the atomic writer (its temporary folder is removed), then exits

    signal.signal(signal.SIGTERM, on_term)


def pool_initializer(setup: WorkerSetup) -> None:
    ignore_interrupts()
    set_up(setup)


def _marker(spec: dict) -> Path:
    return Path(spec["batch_dir"]) / STATE_DIR / "running" / f"{spec['job'].name}.json"


def run_job(spec: dict, setup: WorkerSetup) -> dict:
    """Run one job (``spec`` from :func:`mitsuface.batch.coordinator.fit_batch`) in this worker.

    Returns a dict: ``status`` ``done`` (with ``summary``) or ``failed`` (with ``error`` and
    ``kind``, for bad inputs: not retried); ``worker`` (the identity); ``died_before`` (markers
    of earlier attempts whose worker died).  Other failures raise (the coordinator retries).
    """
    with _LOCK:
        ident = _set_up(setup)
        marker = _marker(spec)
        died = []
        if marker.exists():
            try:
                died.append(json.loads(marker.read_text()))
            except (OSError, ValueError):
                died.append({"marker": str(marker)})
        marker.parent.mkdir(parents=True, exist_ok=True)
        tmp = marker.with_name(f".{marker.name}.{os.getpid()}")
        tmp.write_text(json.dumps({"host": ident["host"], "pid": ident["pid"], "attempt": spec["attempt"],
                                   "started": time.time()}))
        os.replace(tmp, marker)
        base = {"worker": ident, "died_before": died}
        try:
            return {**_run(spec, ident), **base}
        finally:
            marker.unlink(missing_ok=True)
            if _STATE.get("stopping"):
                os._exit(143)  # stopped by the coordinator: no result to send


def _run(spec: dict, ident: dict) -> dict:

    job, options = spec["job"], spec["options"]
    schedule = fit_schedule(options)  # rebuilt here (a Schedule holds mapping proxies, which do not pickle)
    if options.key(schedule) != spec["key"]["options"]:
        raise RuntimeError(f"worker {ident['host']}:{ident['pid']}: the schedule {options.schedule} reads "
                           "differently here than where the batch started")
    model = _STATE["model"]
    if model.id != spec["key"]["model_id"]:
        raise RuntimeError(f"worker {ident['host']}:{ident['pid']} holds model {model.id}, "
                           f"the batch {spec['key']['model_id']}")
    t0 = time.perf_counter()
    try:
        lms = check_fit_inputs(list(job.images), list(job.landmarks), no_limits=options.no_limits,
                               detector=options.detector)
        from ..results.run import load_photos

        photos = load_photos(job.images, lms, options)
    except (InputFileError, ArgumentError) as e:
        return {"status": "failed", "kind": JOB_FAILED_INPUT, "error": str(e),
                "wall_s": round(time.perf_counter() - t0, 2)}
    worker = {k: ident[k] for k in ("host", "pid", "variant")}
    doc: dict = {}

    def write_job(path: Path, summary: dict) -> None:
        doc.update(job_document(job, spec["key"], summary, worker, spec["attempt"]))
        path.write_text(json.dumps(doc, indent=1))

    files, summary = fit_and_write(model, photos, job.images, spec["out"], options, schedule,
                                   extra_files={"job.json": write_job})
    return {"status": "done", "summary": summary, "document": doc,
            "wall_s": round(time.perf_counter() - t0, 2)}
