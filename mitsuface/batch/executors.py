"""Where batch jobs run: a local pool of warm worker processes, or a Dask distributed cluster.

Both give the coordinator (:func:`mitsuface.batch.coordinator.fit_batch`) the same small interface:
``start(setup)`` (set every worker up; their identities), ``probe(read, write)`` (what every
worker finds at the batch's paths), ``free(in_flight)`` (how many more jobs to hand out now),
``submit(spec)``, ``outcome(handle)`` once ``handle.done()``, ``after_death(handle)``,
``stop()`` (Ctrl-C) and ``close()``.

:class:`LocalPool` runs N worker processes started with the ``spawn`` method, each its own
one-process :class:`concurrent.futures.ProcessPoolExecutor`, so a worker that dies (SIGKILL,
out of memory) breaks only its own pool: its job is known, recorded and retried, a new
warm worker takes the slot and the other workers go on undisturbed.

:class:`DaskExecutor` hands the jobs to a ``dask.distributed.Client`` (an address such as
``tcp://HOST:PORT``, or a client of yours).  Every worker must already have the same
mitsuface (version and code), and must see the model, the inputs and the batch folder
at the same paths (a shared file system): workers write their results into the batch
folder themselves.  The coordinator hands out absolute paths only, and refuses (before any job)
a worker that cannot read the first job's inputs or write into the batch folder
(:func:`check_access`).  Dask reschedules a job whose worker died (the scheduler's
``distributed.scheduler.allowed-failures``); the death is still recorded (see
:mod:`.worker`), and a job Dask gives up on (``KilledWorker``) is retried by the
coordinator like any failure.
"""
from __future__ import annotations

import multiprocessing
import os
import signal
import time
import uuid
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

from .worker import WorkerSetup, identity, pool_initializer, probe, run_job, set_up

__all__ = ["LocalPool", "DaskExecutor", "make_executor", "check_identities", "check_access", "WorkerMismatchError",
           "WorkerAccessError", "default_workers", "IDENTITY_FIELDS"]

IDENTITY_FIELDS = ("mitsuface", "code", "model_id", "variant", "mitsuba", "drjit")
"""What must be the same on every worker."""


class WorkerMismatchError(ValueError):
    """A worker differs from the batch in mitsuface, model or variant (or lacks mitsuface)."""


class WorkerAccessError(WorkerMismatchError):
    """A worker cannot read the batch's inputs or write into its folder at the paths the
    coordinator uses (no shared file system, or not mounted there)."""


def default_workers() -> int:
    """One worker per two cores (each worker's Dr.Jit uses several threads), at least 1."""
    return max(1, (os.cpu_count() or 1) // 2)


def check_identities(identities: list[dict], expected: dict) -> dict:
    """The common identity of the workers; raises WorkerMismatchError naming a worker that differs."""
    if not identities:
        raise WorkerMismatchError("no worker answered the set-up")
    ref = dict(identities[0])
    for k, v in expected.items():
        if v is not None and ref.get(k) != v:
            raise WorkerMismatchError(f"worker {_where(ref)}: expected {k} {v}, found {ref.get(k)}")
    for ident in identities[1:]:
        for k in IDENTITY_FIELDS:
            if ident.get(k) != ref.get(k):
                raise WorkerMismatchError(f"worker {_where(ident)}: expected {k} {ref.get(k)} (as on "
                                          f"{_where(ref)}), found {ident.get(k)}")
    return {k: ref.get(k) for k in IDENTITY_FIELDS}


def check_access(reports: list[dict], what: dict[str, str]) -> None:
    """Raises WorkerAccessError naming the first worker (of :func:`~.worker.probe` ``reports``)
    that found a problem at one of the batch's paths; ``what``: path -> what it is (shown)."""
    for r in reports:
        for p in r["problems"]:
            worker = _where(r) + (f" ({r['address']})" if r.get("address") else "")
            verb = "read" if p["access"] == "read" else "write in"
            raise WorkerAccessError(
                f"worker {worker}: expected to {verb} {p['path']} ({what.get(p['path'], 'a batch path')}) "
                f"at the same path as the coordinator, found {p['found']} (every worker must see the inputs and "
                "--out on a shared file system)")


def _where(ident: dict) -> str:
    return f"{ident.get('host')}:{ident.get('pid')}"


def _line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0]}" if text else type(e).__name__


# ------------------------------------------------------------------ local
@dataclass
class _Slot:
    pool: ProcessPoolExecutor
    identity: dict
    busy: bool = False


@dataclass
class _LocalHandle:
    slot: int
    future: object

    def done(self) -> bool:
        return self.future.done()


class LocalPool:
    """N warm worker processes on this machine (``spawn``ed, one Mitsuba/Dr.Jit state each)."""

    kind = "local"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = int(workers or default_workers())
        if self.workers < 1:
            raise ValueError(f"workers: expected at least 1, found {self.workers}")
        self._slots: list[_Slot] = []
        self._setup: WorkerSetup | None = None
        self.restarts = 0

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=pool_initializer, initargs=(self._setup,))

    def start(self, setup: WorkerSetup) -> list[dict]:
        self._setup = setup
        pools = [self._new_pool() for _ in range(self.workers)]
        futures = [p.submit(identity) for p in pools]  # all start and warm up at once
        try:
            idents = [f.result() for f in futures]
        except BaseException as e:
            for p in pools:
                _terminate(p)
            if isinstance(e, Exception):
                raise WorkerMismatchError(f"local worker set-up failed: {_line(e)}") from e
            raise
        self._slots = [_Slot(p, i) for p, i in zip(pools, idents)]
        return idents

    def probe(self, read: list[str], write: str) -> list[dict]:
        """:func:`~.worker.probe` on every worker."""
        return [f.result() for f in [s.pool.submit(probe, read, write) for s in self._slots]]

    def free(self, in_flight: int) -> int:
        return sum(not s.busy for s in self._slots)

    def submit(self, spec: dict) -> _LocalHandle:
        k = next(i for i, s in enumerate(self._slots) if not s.busy)
        self._slots[k].busy = True
        return _LocalHandle(k, self._slots[k].pool.submit(run_job, spec, self._setup))

    def outcome(self, h: _LocalHandle) -> tuple[str, object]:
        """("ok", result) | ("died", message) | ("error", message)."""
        self._slots[h.slot].busy = False
        e = h.future.exception()
        if e is None:
            return "ok", h.future.result()
        if isinstance(e, BrokenProcessPool):
            pid = self._slots[h.slot].identity.get("pid")
            return "died", f"worker process {pid} died while fitting (killed by a signal or out of memory)"
        return "error", _line(e)

    def after_death(self, h: _LocalHandle) -> None:
        """A new warm worker in the dead one's slot."""
        old = self._slots[h.slot].pool
        old.shutdown(wait=False, cancel_futures=True)
        pool = self._new_pool()
        self._slots[h.slot] = _Slot(pool, pool.submit(identity).result())
        self.restarts += 1

    def identities(self) -> list[dict]:
        return [s.identity for s in self._slots]

    def stop(self) -> None:
        """Ctrl-C: stop every worker now (SIGTERM: a worker's writer removes its temporary folder)."""
        for s in self._slots:
            _terminate(s.pool, s.identity.get("pid"))
        self._slots = []

    def close(self) -> None:
        for s in self._slots:
            s.pool.shutdown(wait=True, cancel_futures=True)
        self._slots = []


def _terminate(pool: ProcessPoolExecutor, pid: int | None = None) -> None:
    if pid:
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + 10.0
    while pid and time.monotonic() < deadline and _alive(pid):
        time.sleep(0.05)
    if pid and _alive(pid):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    pool.shutdown(wait=True, cancel_futures=True)


def _alive(pid: int) -> bool:
    """Running (a zombie, reaped or not, counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True


# ------------------------------------------------------------------ Dask
class DaskExecutor:
    """Jobs on a Dask distributed cluster (``tcp://HOST:PORT`` or a ``distributed.Client``)."""

    kind = "dask"

    def __init__(self, client_or_address) -> None:
        self._client = None if isinstance(client_or_address, str) else client_or_address
        self._address = client_or_address if isinstance(client_or_address, str) else None
        self._own = self._client is None
        self._setup: WorkerSetup | None = None
        self._idents: list[dict] = []
        self._futures: list = []
        self._n_workers = 0
        self._checked = 0.0

    @property
    def client(self):
        return self._client

    def start(self, setup: WorkerSetup) -> list[dict]:
        from distributed import Client

        self._setup = setup
        if self._client is None:
            try:
                self._client = Client(self._address, timeout="30s")
            except (OSError, TimeoutError) as e:
                raise WorkerMismatchError(f"--scheduler {self._address}: expected a reachable Dask scheduler, "
                                          f"found {_line(e)}") from None
        try:
            self._client.wait_for_workers(1, timeout=60)
        except TimeoutError:
            raise WorkerMismatchError(f"Dask scheduler {self._client.scheduler.address}: expected at least one "
                                      "worker, found none within 60 s") from None
        workers = sorted(self._client.scheduler_info()["workers"])
        tag = uuid.uuid4().hex[:8]
        futs = [self._client.submit(set_up, setup, workers=[w], allow_other_workers=False, pure=False,
                                    key=f"mitsuface-setup-{tag}-{i}") for i, w in enumerate(workers)]
        idents = []
        for w, f in zip(workers, futs):
            try:
                idents.append({**f.result(), "address": w})
            except (ImportError, AttributeError) as e:
                raise WorkerMismatchError(f"Dask worker {w}: expected mitsuface installed (fit-batch installs "
                                          f"nothing on workers), found {_line(e)}") from None
            except Exception as e:  # noqa: BLE001 -- e.g. a model file the worker cannot see
                raise WorkerMismatchError(f"Dask worker {w}: set-up failed: {_line(e)}") from None
        self._idents = idents
        self._n_workers = len(workers)
        self._checked = time.monotonic()
        return idents

    def probe(self, read: list[str], write: str) -> list[dict]:
        """:func:`~.worker.probe` on every worker set up by :meth:`start`, each on its own."""
        tag = uuid.uuid4().hex[:8]
        futs = [self._client.submit(probe, read, write, workers=[i["address"]], allow_other_workers=False,
                                    pure=False, key=f"mitsuface-probe-{tag}-{k}") for k, i in enumerate(self._idents)]
        out = []
        for ident, f in zip(self._idents, futs):
            try:
                out.append({**f.result(timeout=120), "address": ident["address"]})
            except Exception as e:  # noqa: BLE001 -- e.g. the worker left
                raise WorkerAccessError(f"Dask worker {ident['address']}: the check of the batch's paths "
                                        f"failed: {_line(e)}") from None
        return out

    def free(self, in_flight: int) -> int:
        if time.monotonic() - self._checked > 5.0:  # workers come and go
            self._n_workers = len(self._client.scheduler_info()["workers"])
            self._checked = time.monotonic()
        return max(1, self._n_workers) - in_flight

    def submit(self, spec: dict):
        key = f"mitsuface-fit-{spec['job'].name}-{uuid.uuid4().hex[:8]}"
        f = self._client.submit(run_job, spec, self._setup, pure=False, key=key, retries=0)
        self._futures.append(f)
        return f

    def outcome(self, f) -> tuple[str, object]:
        from distributed import KilledWorker

        self._futures = [g for g in self._futures if g is not f]
        if f.status == "finished":
            return "ok", f.result()
        if f.status == "cancelled":
            return "error", "cancelled by the scheduler"
        e = f.exception()
        if isinstance(e, KilledWorker):
            return "died", f"Dask gave the job up after its workers died ({_line(e)})"
        return "error", _line(e)

    def after_death(self, f) -> None:
        pass

    def identities(self) -> list[dict]:
        return list(self._idents)

    def stop(self) -> None:
        """Ctrl-C: cancel what has not started; a job already running finishes its own folder."""
        if self._futures:
            self._client.cancel(self._futures)
        self._futures = []
        self.close()

    def close(self) -> None:
        if self._own and self._client is not None:
            self._client.close()
            self._client = None


def make_executor(executor=None, workers: int | None = None):
    """``None``/``"local"`` -> LocalPool(workers); ``"tcp://..."`` or a Client -> DaskExecutor;
    an executor of this module as it is."""
    if executor is None or executor == "local":
        return LocalPool(workers)
    if isinstance(executor, (LocalPool, DaskExecutor)):
        return executor
    if isinstance(executor, str):
        return DaskExecutor(executor)
    try:
        from distributed import Client
    except ImportError:
        Client = ()
    if Client and isinstance(executor, Client):
        return DaskExecutor(executor)
    raise TypeError(f"executor: expected None, 'local', a LocalPool, a Dask address or distributed.Client, "
                    f"found {type(executor).__name__}")
