"""Fitting a dataset: many fits into one folder, resumable, locally or on Dask distributed.

``fit_batch(jobs, out, executor=...)`` (``mitsuface fit-batch MANIFEST --out DIR``) runs one
fit per job -- the photos of one person, see :mod:`mitsuface.batch.manifest` -- with the same
:class:`~mitsuface.results.run.FitOptions` for every job:

* **Where.** By default a local pool of warm worker processes
  (:class:`~mitsuface.batch.executors.LocalPool`: each loads the model and Mitsuba once and
  reuses its compiled kernels from photo to photo); with a ``dask.distributed.Client`` or a
  scheduler address (``tcp://HOST:PORT``) the jobs go to that cluster.  Every worker is set
  up once and must report the same mitsuface (version and code digest), model id and
  variant; nothing is installed on it.
* **Resumable and safe.** Each job writes ``out/JOB/`` as a set (built beside it and swapped
  in, with its ``job.json``: model id, options and input checksums); a rerun skips a job
  whose folder is complete with the same key.  A job whose inputs are bad is recorded as
  failed (not retried); one that raises, or whose worker dies, is recorded and retried up to
  ``retries`` times, and never stops the other jobs.  Ctrl-C (SIGINT/SIGTERM on the command
  line) stops the workers, removes their temporary folders and writes the results of what
  finished; only complete job folders remain.  One batch at a time per folder (a lock).
* **Progress and results.** A live line on stderr (:mod:`mitsuface.batch.progress`); at the
  end ``results.csv``, ``results.json`` and ``report.html`` (:mod:`mitsuface.batch.report`).

The coordinator (this process) never imports Mitsuba: it reads the manifest, loads the model
for its id, hashes the inputs, hands out jobs and writes the results.
"""
from __future__ import annotations

import fcntl
import os
import shutil
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

from .. import __version__
from ..data import load_default_model
from ..io.atomic import is_replaceable_result
from ..io.errors import InputFileError
from ..io.formats import load_any_model
from ..results.run import FitOptions, fit_schedule
from .executors import IDENTITY_FIELDS, WorkerMismatchError, check_identities, make_executor
from .jobs import Job, is_complete, job_key, read_job_file, result_fields
from .progress import Progress
from .report import write_results
from .worker import STATE_DIR, WorkerSetup, code_digest

__all__ = ["fit_batch", "BatchResult", "FitOptions", "Job", "DEFAULT_RETRIES"]

DEFAULT_RETRIES = 2
"""Retries of a job that raised or whose worker died (3 attempts in all)."""
POLL_S = 0.1


@dataclass
class BatchResult:
    """What a batch did: one row per job (as in ``results.json``) and the counts."""

    out: Path
    rows: list[dict]
    counts: dict[str, int]
    files: dict[str, Path] = field(default_factory=dict)
    wall_s: float = 0.0
    interrupted: bool = False

    @property
    def failed(self) -> list[str]:
        return [r["job"] for r in self.rows if r["status"] == "failed"]


def _model_id(path) -> str:
    return (load_default_model() if path in (None, "default") else load_any_model(path)).id


def _lock(out: Path):
    state = out / STATE_DIR
    state.mkdir(parents=True, exist_ok=True)
    f = open(state / "lock", "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        who = f.read().strip() or "another process"
        f.close()
        raise InputFileError(out, "a batch folder no other fit-batch is writing", f"one in use by {who}") from None
    f.seek(0)
    f.truncate()
    f.write(f"fit-batch pid {os.getpid()}\n")
    f.flush()
    return f


def _remove_temporaries(out: Path, name: str) -> None:
    """Temporary folders of a job's atomic writer left by a worker that was killed."""
    for p in list(out.glob(f".{name}.new.*")) + list(out.glob(f".{name}.old.*")):
        shutil.rmtree(p, ignore_errors=True)


def _row(job: Job, options_key: dict) -> dict:
    return {"job": job.name, "person": job.person, "images": list(job.images), "landmarks": list(job.landmarks),
            "status": "not run", "attempts": 0, "errors": [], "seconds": None, "wall_s": None,
            "final_energy": None, "terms": {}, "landmark_error_px": None, "landmark_error_px_per_image": [],
            "model_id": None, "worker": None, "error": None, "folder": job.name, "options": options_key}


def _fill(row: dict, result: dict) -> None:
    for k in ("seconds", "final_energy", "terms", "landmark_error_px", "landmark_error_px_per_image", "model_id"):
        if k in result:
            row[k] = result[k]


def fit_batch(jobs: Iterable[Job], out, *, options: FitOptions | None = None, executor=None,
              workers: int | None = None, retries: int = DEFAULT_RETRIES, progress: bool = True,
              stream=None) -> BatchResult:
    """Fit every job into ``out/JOB/`` (see the module docstring).

    Args:
        jobs: :class:`~mitsuface.batch.jobs.Job` s (e.g. from
            :func:`mitsuface.batch.manifest.read_manifest`), with unique names.
        options: fit options for every job (default: :class:`FitOptions()`).
        executor: None or ``"local"`` (a pool of ``workers`` processes), a
            :class:`~mitsuface.batch.executors.LocalPool`, a ``dask.distributed.Client`` or
            a scheduler address ``"tcp://HOST:PORT"``.
        retries: how often a job that raised or whose worker died is tried again.
        progress: print the live progress line to ``stream`` (stderr).
    Raises:
        InputFileError: ``out`` is not a usable folder or is in use by another batch; a
            schedule or model file is bad.
        WorkerMismatchError: a worker differs from the batch (mitsuface, model, variant).
        KeyboardInterrupt: after the clean-up (results written for what finished).
    """
    t_start = time.perf_counter()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputFileError(out, "a folder for the batch's results", "a file")
    options = options or FitOptions()
    jobs = list(jobs)
    names = [j.name for j in jobs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"jobs: expected unique names, found {dup} more than once")
    if retries < 0:
        raise ValueError(f"retries: expected 0 or more, found {retries}")
    schedule = fit_schedule(options)
    model_id = _model_id(options.model)
    okey = options.key(schedule)
    out.mkdir(parents=True, exist_ok=True)
    lock = _lock(out)
    running_dir = out / STATE_DIR / "running"
    rows = {j.name: _row(j, okey) for j in jobs}
    pending: deque = deque()
    for job in jobs:
        row = rows[job.name]
        _remove_temporaries(out, job.name)  # under the lock: no other batch writes here
        try:
            key = job_key(job, model_id, okey)
        except OSError as e:
            row.update(status="failed", error=f"{e.filename}: could not read ({e.strerror})")
            continue
        folder = out / job.name
        if is_complete(folder, key):
            doc = read_job_file(folder)
            row.update(status="skipped", attempts=doc.get("attempt", 1),
                       worker=_worker_name(doc.get("worker") or {}))
            _fill(row, doc.get("result", {}))
            continue
        if folder.exists() and not is_replaceable_result(folder):
            row.update(status="failed", error=f"{folder}: expected nothing there or a result of an earlier run, "
                                              "found a folder of other files (left as it is)")
            continue
        pending.append((job, key))
    shutil.rmtree(running_dir, ignore_errors=True)
    counts = lambda: {s: sum(r["status"] == s for r in rows.values())  # noqa: E731
                      for s in ("done", "skipped", "failed", "not run")}
    prog = Progress(len(jobs), stream=stream, enabled=progress)
    meta = {"folder": str(out), "model_id": model_id, "mitsuface": __version__, "options": okey,
            "variant": None, "executor": None, "workers": 0, "retries": retries}
    ex = None
    in_flight: list = []  # (handle, job, key)
    interrupted = False
    n_done_now = 0
    try:
        if pending:
            ex = make_executor(executor, workers)
            meta["executor"] = ex.kind
            setup = WorkerSetup(options.model, options.variant, options.deterministic)
            common = check_identities(ex.start(setup), {
                "mitsuface": __version__, "code": code_digest(), "model_id": model_id,
                "variant": None if options.variant == "auto" else options.variant})
            meta.update(variant=common["variant"], workers=len(ex.identities()),
                        worker_identity=common, worker_setup_s=[i.get("setup_s") for i in ex.identities()])
        submissions = {n: 0 for n in names}
        while pending or in_flight:
            while pending and ex.free(len(in_flight)) > 0:
                job, key = pending.popleft()
                (running_dir / f"{job.name}.json").unlink(missing_ok=True)
                submissions[job.name] += 1
                rows[job.name]["attempts"] += 1
                spec = {"job": job, "key": key, "options": options,
                        "out": str(out / job.name), "batch_dir": str(out), "attempt": rows[job.name]["attempts"]}
                in_flight.append((ex.submit(spec), job, key))
            finished = [x for x in in_flight if x[0].done()]
            c = counts()
            if not finished:
                prog.update(c["done"], c["failed"], len(in_flight), c["skipped"])
                time.sleep(POLL_S)
                continue
            for item in finished:
                in_flight.remove(item)
                h, job, key = item
                row = rows[job.name]
                kind, val = ex.outcome(h)
                if kind == "ok":
                    _check_worker(val["worker"], common)
                    for d in val.get("died_before", []):
                        row["attempts"] += 1
                        row["errors"].append(f"worker {d.get('host')}:{d.get('pid')} died while fitting "
                                             "(the cluster ran the job again)")
                    row["worker"] = _worker_name(val["worker"])
                    row["wall_s"] = val.get("wall_s")
                    if val["status"] == "done":
                        row.update(status="done", error=None)
                        _fill(row, result_fields(val["summary"]))
                        n_done_now += 1
                    else:
                        row.update(status="failed", error=val["error"])
                        row["errors"].append(val["error"])
                        prog.note(f"{job.name}: failed: {val['error']}")
                    continue
                row["errors"].append(val)
                if kind == "died":
                    ex.after_death(h)
                    if ex.kind == "local":
                        _remove_temporaries(out, job.name)
                if submissions[job.name] <= retries:
                    prog.note(f"{job.name}: attempt {submissions[job.name]} failed ({val}); retrying")
                    pending.append((job, key))
                else:
                    row.update(status="failed", error=val)
                    prog.note(f"{job.name}: failed after {submissions[job.name]} attempts: {val}")
        c = counts()
        prog.update(c["done"], c["failed"], 0, c["skipped"], force=True)
    except BaseException as e:  # Ctrl-C, or an error of the coordinator: stop the workers now
        interrupted = isinstance(e, KeyboardInterrupt)
        if ex is not None:
            ex.stop()
            ex = None
        for _, job, key in in_flight:
            if is_complete(out / job.name, key):  # swapped in just before the stop
                doc = read_job_file(out / job.name) or {}
                rows[job.name].update(status="done", worker=_worker_name(doc.get("worker") or {}))
                _fill(rows[job.name], doc.get("result", {}))
            else:
                rows[job.name]["errors"].append("interrupted" if interrupted else f"stopped: {e}")
            _remove_temporaries(out, job.name)
        raise
    finally:
        prog.close()
        if ex is not None:
            ex.close()
        try:
            if interrupted:
                shutil.rmtree(running_dir, ignore_errors=True)
            wall = time.perf_counter() - t_start
            c = counts()
            meta.update(counts=c, wall_s=round(wall, 2), interrupted=interrupted,
                        fits_per_hour=round(3600.0 * n_done_now / wall, 2) if wall > 0 else None)
            ordered = [rows[n] for n in names]
            files = write_results(out, ordered, meta)
        finally:
            lock.close()
    return BatchResult(out, ordered, c, files, round(wall, 2), interrupted)


def _worker_name(w: dict) -> str | None:
    return f"{w['host']}:{w['pid']}" if w.get("host") else None


def _check_worker(ident: dict, common: dict) -> None:
    """A worker that joined later must match the ones set up at the start."""
    for k in IDENTITY_FIELDS:
        if k in ident and ident.get(k) != common.get(k):
            raise WorkerMismatchError(f"worker {_worker_name(ident)}: expected {k} {common.get(k)}, "
                                      f"found {ident.get(k)}")
