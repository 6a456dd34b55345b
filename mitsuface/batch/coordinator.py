"""Fitting a dataset: many fits into one folder, resumable, locally or on Dask distributed.

``fit_batch(jobs, out, executor=...)`` (``mitsuface fit-batch MANIFEST --out DIR``) runs one
fit per job -- the photos of one person, see :mod:`mitsuface.batch.manifest` -- with the same
:class:`~mitsuface.results.run.FitOptions` for every job:

* **Where.** By default a local pool of warm worker processes
  (:class:`~mitsuface.batch.executors.LocalPool`: each loads the model and Mitsuba once and
  reuses its compiled kernels from photo to photo); with a ``dask.distributed.Client`` or a
  scheduler address (``tcp://HOST:PORT``) the jobs go to that cluster.  Every worker is set
  up once and must report the same mitsuface (version and code digest), model id and
  variant; nothing is installed on it.  Every path handed out (images, landmarks, ``out``,
  the model and schedule files) is made absolute here first, and every worker must read the
  first job's inputs and write into ``out`` at those paths, else the batch is refused before
  any job runs (nothing is written; see :func:`~mitsuface.batch.executors.check_access`).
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
from .executors import IDENTITY_FIELDS, WorkerMismatchError, check_access, check_identities, make_executor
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


def _remove_made(made: list[Path]) -> None:
    """Remove the batch folder and its state folder if this run made them (and they hold
    nothing but the state), under the lock."""
    for p in made:
        if p.name == STATE_DIR:
            shutil.rmtree(p, ignore_errors=True)
        elif p.is_dir() and [q.name for q in p.iterdir()] in ([], [STATE_DIR]):
            shutil.rmtree(p, ignore_errors=True)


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
        WorkerMismatchError: a worker differs from the batch (mitsuface, model, variant);
            :class:`~mitsuface.batch.executors.WorkerAccessError`, a worker cannot read the
            inputs or write into ``out``.  Raised before any job is handed out, nothing is
            written (a folder ``out`` made by this call is removed again).
        KeyboardInterrupt: after the clean-up (results written for what finished).
    """
    t_start = time.perf_counter()
    out = Path(os.path.abspath(out))  # workers in other folders or on other machines see the same paths
    if out.exists() and not out.is_dir():
        raise InputFileError(out, "a folder for the batch's results", "a file")
    options = (options or FitOptions()).absolute()
    jobs = [j.absolute() for j in jobs]
    names = [j.name for j in jobs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"jobs: expected unique names, found {dup} more than once")
    if retries < 0:
        raise ValueError(f"retries: expected 0 or more, found {retries}")
    schedule = fit_schedule(options)
    batch = _Batch(jobs, out, options, _model_id(options.model), options.key(schedule), retries,
                   Progress(len(jobs), stream=stream, enabled=progress))
    made = [p for p in (out, out / STATE_DIR) if not p.exists()]
    out.mkdir(parents=True, exist_ok=True)
    lock = _lock(out)
    refused = False
    try:
        batch.plan()
        try:
            batch.run(executor, workers)
        except BaseException as e:  # Ctrl-C, or an error of the coordinator: stop the workers now
            refused = isinstance(e, WorkerMismatchError) and not any(batch.submissions.values())
            batch.stop(e)
            raise
        finally:
            batch.close()
            if refused:  # no job ran: leave the folder as it was
                _remove_made(made)
            else:
                files = batch.write_results(time.perf_counter() - t_start)
    finally:
        lock.close()
    return BatchResult(out, batch.ordered(), batch.counts(), files, batch.meta["wall_s"], batch.interrupted)


class _Batch:
    """The coordinator's state: one row per job, the jobs to run, the ones in flight."""

    def __init__(self, jobs: list[Job], out: Path, options: FitOptions, model_id: str, okey: dict, retries: int,
                 progress: Progress):
        self.jobs, self.out, self.options, self.model_id, self.okey = jobs, out, options, model_id, okey
        self.retries, self.prog = retries, progress
        self.rows = {j.name: _row(j, okey) for j in jobs}
        self.pending: deque = deque()
        self.in_flight: list = []  # (handle, job, key)
        self.submissions = {j.name: 0 for j in jobs}
        self.ex = None
        self.common: dict = {}
        self.interrupted = False
        self.n_done_now = 0
        self.running_dir = out / STATE_DIR / "running"
        self.meta = {"folder": str(out), "model_id": model_id, "mitsuface": __version__, "options": okey,
                     "variant": None, "executor": None, "workers": 0, "retries": retries}

    def counts(self) -> dict[str, int]:
        return {s: sum(r["status"] == s for r in self.rows.values()) for s in ("done", "skipped", "failed", "not run")}

    def ordered(self) -> list[dict]:
        return [self.rows[j.name] for j in self.jobs]

    def plan(self) -> None:
        """Skip the jobs whose folders are complete with the same key; queue the others."""
        for job in self.jobs:
            row = self.rows[job.name]
            _remove_temporaries(self.out, job.name)  # under the lock: no other batch writes here
            try:
                key = job_key(job, self.model_id, self.okey)
            except OSError as e:
                row.update(status="failed", error=f"{e.filename}: could not read ({e.strerror})")
                continue
            folder = self.out / job.name
            if is_complete(folder, key):
                doc = read_job_file(folder)
                row.update(status="skipped", attempts=doc.get("attempt", 1),
                           worker=_worker_name(doc.get("worker") or {}))
                _fill(row, doc.get("result", {}))
            elif folder.exists() and not is_replaceable_result(folder):
                row.update(status="failed", error=f"{folder}: expected nothing there or a result of an earlier run, "
                                                  "found a folder of other files (left as it is)")
            else:
                self.pending.append((job, key))
        shutil.rmtree(self.running_dir, ignore_errors=True)

    def run(self, executor, workers) -> None:
        """Start the workers (if there is work) and keep them busy until every job has ended."""
        if self.pending:
            self._start(executor, workers)
        while self.pending or self.in_flight:
            while self.pending and self.ex.free(len(self.in_flight)) > 0:
                self._submit(*self.pending.popleft())
            finished = [x for x in self.in_flight if x[0].done()]
            if not finished:
                c = self.counts()
                self.prog.update(c["done"], c["failed"], len(self.in_flight), c["skipped"])
                time.sleep(POLL_S)
                continue
            for item in finished:
                self.in_flight.remove(item)
                self._collect(*item)
        c = self.counts()
        self.prog.update(c["done"], c["failed"], 0, c["skipped"], force=True)

    def _start(self, executor, workers) -> None:
        o = self.options
        self.ex = make_executor(executor, workers)
        self.meta["executor"] = self.ex.kind
        self.common = check_identities(self.ex.start(WorkerSetup(o.model, o.variant, o.deterministic)), {
            "mitsuface": __version__, "code": code_digest(), "model_id": self.model_id,
            "variant": None if o.variant == "auto" else o.variant})
        self._probe()
        self.meta.update(variant=self.common["variant"], workers=len(self.ex.identities()),
                         worker_identity=self.common, worker_setup_s=[i.get("setup_s") for i in self.ex.identities()])

    def _probe(self) -> None:
        """Every worker must read the first job's inputs (and the schedule) and write into the
        batch folder at the coordinator's paths (WorkerAccessError names the first that cannot)."""
        job = self.pending[0][0]
        what = {}
        for k, (img, lm) in enumerate(zip(job.images, job.landmarks)):
            what[img] = f"photo {k + 1} of job {job.name}"
            if lm != "auto":
                what.setdefault(lm, f"the landmarks of photo {k + 1} of job {job.name}")
        if self.options.schedule:
            what.setdefault(self.options.schedule, "--schedule")
        check_access(self.ex.probe(list(what), str(self.out)), {**what, str(self.out): "--out, the batch folder"})

    def _submit(self, job: Job, key: dict) -> None:
        (self.running_dir / f"{job.name}.json").unlink(missing_ok=True)
        self.submissions[job.name] += 1
        row = self.rows[job.name]
        row["attempts"] += 1
        spec = {"job": job, "key": key, "options": self.options, "out": str(self.out / job.name),
                "batch_dir": str(self.out), "attempt": row["attempts"]}
        self.in_flight.append((self.ex.submit(spec), job, key))

    def _collect(self, h, job: Job, key: dict) -> None:
        """Record a finished job: done, failed for bad inputs, or retried after an error or a death."""
        row = self.rows[job.name]
        kind, val = self.ex.outcome(h)
        if kind == "ok":
            _check_worker(val["worker"], self.common)
            for d in val.get("died_before", []):
                row["attempts"] += 1
                row["errors"].append(f"worker {d.get('host')}:{d.get('pid')} died while fitting "
                                     "(the cluster ran the job again)")
            row["worker"] = _worker_name(val["worker"])
            row["wall_s"] = val.get("wall_s")
            if val["status"] == "done":
                row.update(status="done", error=None)
                _fill(row, result_fields(val["summary"]))
                self.n_done_now += 1
            else:
                row.update(status="failed", error=val["error"])
                row["errors"].append(val["error"])
                self.prog.note(f"{job.name}: failed: {val['error']}")
            return
        row["errors"].append(val)
        if kind == "died":
            self.ex.after_death(h)
            if self.ex.kind == "local":
                _remove_temporaries(self.out, job.name)
        n = self.submissions[job.name]
        if n <= self.retries:
            self.prog.note(f"{job.name}: attempt {n} failed ({val}); retrying")
            self.pending.append((job, key))
        else:
            row.update(status="failed", error=val)
            self.prog.note(f"{job.name}: failed after {n} attempts: {val}")

    def stop(self, e: BaseException) -> None:
        """Stop the workers now; a job swapped in just before counts as done."""
        self.interrupted = isinstance(e, KeyboardInterrupt)
        if self.ex is not None:
            self.ex.stop()
            self.ex = None
        for _, job, key in self.in_flight:
            row = self.rows[job.name]
            if is_complete(self.out / job.name, key):
                doc = read_job_file(self.out / job.name) or {}
                row.update(status="done", worker=_worker_name(doc.get("worker") or {}))
                _fill(row, doc.get("result", {}))
            else:
                row["errors"].append("interrupted" if self.interrupted else f"stopped: {e}")
            _remove_temporaries(self.out, job.name)

    def close(self) -> None:
        self.prog.close()
        if self.ex is not None:
            self.ex.close()
            self.ex = None

    def write_results(self, wall: float) -> dict[str, Path]:
        if self.interrupted:
            shutil.rmtree(self.running_dir, ignore_errors=True)
        self.meta.update(counts=self.counts(), wall_s=round(wall, 2), interrupted=self.interrupted,
                         fits_per_hour=round(3600.0 * self.n_done_now / wall, 2) if wall > 0 else None)
        return write_results(self.out, self.ordered(), self.meta)


def _worker_name(w: dict) -> str | None:
    return f"{w['host']}:{w['pid']}" if w.get("host") else None


def _check_worker(ident: dict, common: dict) -> None:
    """A worker that joined later must match the ones set up at the start."""
    for k in IDENTITY_FIELDS:
        if k in ident and ident.get(k) != common.get(k):
            raise WorkerMismatchError(f"worker {_worker_name(ident)}: expected {k} {common.get(k)}, "
                                      f"found {ident.get(k)}")
