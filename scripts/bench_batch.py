"""Throughput of ``mitsuface fit-batch``: warm workers against one ``mitsuface fit`` process per photo.

The jobs are synthetic photos: ``--n`` faces drawn from the default model's prior (a sparse
expression), posed within +-30 degrees of yaw, lit by a random directed light plus ambient,
path traced at 256x256 (PBR, 32 spp) over a grey background, each with its 68 projected
landmarks (1 px Gaussian noise) in a ``.pts`` beside it.  The same jobs are then fitted

1. **one process per photo**: ``mitsuface fit PHOTO --landmarks PTS`` run one after the
   other, each paying the interpreter start, imports, model load, the Mitsuba variant and
   the first kernel compilations;
2. **fit-batch, W workers** for each W in ``--workers`` (default 1 and 2): ``mitsuface
   fit-batch FOLDER --workers W``, a pool of warm processes set up once;
3. **fit-batch on a real Dask cluster** of W workers for each W in ``--dask`` (default none):
   ``dask scheduler`` on 127.0.0.1 (a port the system chooses) and ``dask worker --nworkers W
   --nthreads 1`` started as processes of their own in another folder, then ``mitsuface
   fit-batch photos --scheduler tcp://...`` with relative paths from the work folder; the
   workers are started (interpreter and Dask) before the clock starts, their mitsuface set-up
   (model, variant, warm-up) is inside the batch's wall time as for the local pool;
4. **resume**: the last local batch run again on its complete folder (every job skipped): the
   coordinator's cost per job (hashing inputs, checking the job folder).

Every run is a real command line with the same fit options (``--renderer``, ``--schedule``,
``--iterations-scale``; default: the default schedule, PBR).  Printed and written as JSON
(``--json PATH``): wall time, fits per hour, per-job wall time inside the worker, the
per-photo overhead the warm workers save (mean wall time of one ``mitsuface fit`` process
minus the batch's wall time per job on one worker), bytes written per job, and the load
average of the (shared) machine before and after each run.

Scaling on N machines (from these measurements): the jobs are independent and a worker
never waits for another, so with N machines of W workers each the throughput is N times
that of one machine (``fits_per_hour[W]``), less the coordinator's per-job cost (the
resume figure, milliseconds per job: it caps the batch at ``3600 / resume_s_per_job`` jobs
per hour, far above any cluster here) and the shared file system's bandwidth
(``bytes_per_job`` written per fit: at B bytes/s the cap is ``3600 * B / bytes_per_job``
fits per hour).  The start-up (``setup_s`` per worker) is paid once per worker, not per job.

Usage::

    nice -n 10 .venv/bin/python scripts/bench_batch.py --json out/bench_batch.json
    .venv/bin/python scripts/bench_batch.py --n 12 --iterations-scale 0.3 --workers 1,2
    nice .venv/bin/python scripts/bench_batch.py --n 6 --iterations-scale 0.3 --workers 2 --dask 2
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import benchkit

IMAGE_SIZE = 256
TARGET_SPP = 32
LANDMARK_NOISE_PX = 1.0


def make_photos(folder: Path, n: int, seed: int) -> None:
    """``n`` synthetic photos ``face_XX.png`` with ``face_XX.pts`` in ``folder``."""
    from mitsuface.data import load_default_model
    from mitsuface.fit.landmark_fit import default_camera_for_image
    from mitsuface.io.image import write_png
    from mitsuface.io.landmarks import write_pts
    from mitsuface.model.synthesis import random_face
    from mitsuface.params import Illumination, Pose, RenderParameters, project_points
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings
    from mitsuface.render.variant import choose_variant

    model = load_default_model()
    choose_variant()
    cam = default_camera_for_image(IMAGE_SIZE, IMAGE_SIZE)
    r = FaceRenderer(model, cam, RenderSettings(renderer="pbr", integrator="path", spp=TARGET_SPP))
    d2r = math.pi / 180.0
    for i in range(n):
        rng = np.random.default_rng(seed * 1000 + i)
        c = random_face(model, rng, expression_scale=0.3)
        c = c.replace(expression=np.clip(c.expression, 0.0, 1.0))
        pose = Pose(rng.uniform(-30, 30) * d2r, rng.uniform(-8, 8) * d2r, rng.uniform(-5, 5) * d2r,
                    (rng.uniform(-10, 10), rng.uniform(-10, 10), -rng.uniform(440, 500)))
        il = Illumination((rng.uniform(0.2, 0.5),) * 3, (rng.uniform(1.5, 3.0),) * 3,
                          rng.uniform(-50, 50) * d2r, rng.uniform(-10, 40) * d2r)
        p = RenderParameters(c, pose, cam, il, model_id=model.id)
        rgb, alpha = r.render_numpy(p, seed=i)
        bg = np.full_like(rgb, 0.2) + rng.normal(0, 0.01, rgb.shape).astype(np.float32)
        write_png(folder / f"face_{i:02d}.png", alpha[..., None] * rgb + (1 - alpha[..., None]) * bg)
        lm = project_points(pose.transform(model.vertices(c)[model.ibug68]), cam)
        write_pts(folder / f"face_{i:02d}.pts", lm + rng.normal(0, LANDMARK_NOISE_PX, lm.shape))


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _folder_bytes(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def _env() -> dict:
    """The environment of the processes started here: this checkout's mitsuface first."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(benchkit.ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    return env


def run_cli(args: list, log: Path, cwd: Path | None = None) -> float:
    """Wall seconds of one ``mitsuface`` command line (stderr to ``log``); raises if it fails."""
    t0 = time.perf_counter()
    with open(log, "a") as f:
        r = subprocess.run([sys.executable, "-m", "mitsuface.cli", *map(str, args)], stdout=subprocess.DEVNULL,
                           stderr=f, cwd=cwd, env=_env())
    if r.returncode != 0:
        raise SystemExit(f"mitsuface {' '.join(map(str, args))} failed ({r.returncode}); see {log}")
    return time.perf_counter() - t0


class DaskCluster:
    """``dask scheduler`` and ``dask worker --nworkers W`` as processes of their own in ``folder``."""

    def __init__(self, folder: Path, workers: int) -> None:
        import distributed

        dask = Path(sys.executable).parent / "dask"
        dask = str(dask) if dask.is_file() else shutil.which("dask")
        if not dask:
            raise SystemExit("--dask needs the dask console script (the mitsuface[dask] extra)")
        folder.mkdir(parents=True, exist_ok=True)
        info, self.procs = folder / "scheduler.json", []
        info.unlink(missing_ok=True)
        self._start([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file",
                     str(info)], folder, "scheduler")
        t0 = time.monotonic()
        while not info.is_file() or "address" not in info.read_text():
            if time.monotonic() - t0 > 60 or self.procs[0].poll() is not None:
                self.close()
                raise SystemExit(f"dask scheduler did not start; see {folder / 'scheduler.log'}")
            time.sleep(0.1)
        time.sleep(0.2)
        self.address = json.loads(info.read_text())["address"]
        self._start([dask, "worker", self.address, "--nworkers", str(workers), "--nthreads", "1", "--no-dashboard",
                     "--death-timeout", "60"], folder, "worker")
        with distributed.Client(self.address, timeout="30s") as client:
            client.wait_for_workers(workers, timeout=120)

    def _start(self, cmd: list[str], folder: Path, name: str) -> None:
        with open(folder / f"{name}.log", "w") as log:
            self.procs.append(subprocess.Popen(cmd, cwd=folder, env=_env(), stdout=log, stderr=subprocess.STDOUT,
                                               start_new_session=True))

    def close(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait(10)
        self.procs = []


def _batch_figures(d: Path, wall: float, n: int, load0: float) -> dict:
    res = json.loads((d / "results.json").read_text())
    done = [r for r in res["jobs"] if r["status"] == "done"]
    job_wall = [r["wall_s"] for r in done]
    return {"wall_s": round(wall, 2), "done": len(done), "fits_per_hour": round(3600 * len(done) / wall, 1),
            "wall_s_per_job": round(wall / n, 2), "job_wall_s_mean": round(float(np.mean(job_wall)), 2),
            "job_fit_s_mean": round(float(np.mean([r["seconds"] for r in done])), 2),
            "setup_s": res.get("worker_setup_s"), "load": [load0, _load()], "executor": res.get("executor"),
            "bytes_per_job": int(np.mean([_folder_bytes(d / r["job"]) for r in done]))}


def run_per_photo(photos: Path, work: Path, n: int, fit_flags: list, log: Path) -> dict:
    """1. ``mitsuface fit`` once per photo, one process each."""
    per, load0 = [], _load()
    for i in range(n):
        per.append(run_cli(["fit", photos / f"face_{i:02d}.png", "--landmarks", photos / f"face_{i:02d}.pts",
                            "--out", work / "single" / f"face_{i:02d}", *fit_flags], log))
        print(f"  mitsuface fit face_{i:02d}: {per[-1]:.1f} s", flush=True)
    total = sum(per)
    print(f"one process per photo: {total:.1f} s, {3600 * n / total:.1f} fits/h", flush=True)
    return {"wall_s": round(total, 2), "per_photo_s": [round(x, 2) for x in per], "mean_s": round(total / n, 2),
            "fits_per_hour": round(3600 * n / total, 1), "load": [load0, _load()]}


def run_batch(photos: Path, work: Path, n: int, w: int, fit_flags: list, log: Path) -> dict:
    """2. ``mitsuface fit-batch`` with ``w`` warm workers into a fresh folder."""
    d = work / f"batch_w{w}"
    shutil.rmtree(d, ignore_errors=True)
    load0 = _load()
    wall = run_cli(["fit-batch", photos, "--out", d, "--workers", w, *fit_flags], log)
    b = _batch_figures(d, wall, n, load0)
    print(f"fit-batch --workers {w}: {wall:.1f} s, {b['fits_per_hour']:.1f} fits/h "
          f"(in-worker wall per job {b['job_wall_s_mean']:.1f} s)", flush=True)
    return b


def run_dask(work: Path, n: int, w: int, fit_flags: list, log: Path) -> dict:
    """3. ``mitsuface fit-batch`` on a real Dask cluster of ``w`` workers (relative paths, from the work folder)."""
    d = work / f"dask_w{w}"
    shutil.rmtree(d, ignore_errors=True)
    cluster = DaskCluster(work / f"cluster_w{w}", w)
    try:
        load0 = _load()
        wall = run_cli(["fit-batch", "photos", "--out", d.name, "--scheduler", cluster.address, *fit_flags],
                       log, cwd=work)
    finally:
        cluster.close()
    b = _batch_figures(d, wall, n, load0)
    print(f"fit-batch --scheduler (a Dask cluster of {w} workers): {wall:.1f} s, {b['fits_per_hour']:.1f} "
          f"fits/h (in-worker wall per job {b['job_wall_s_mean']:.1f} s)", flush=True)
    return b


def run_resume(photos: Path, work: Path, n: int, w: int, fit_flags: list, log: Path) -> dict:
    """4. the last batch again on its complete folder: every job skipped."""
    d = work / f"batch_w{w}"
    wall = run_cli(["fit-batch", photos, "--out", d, "--workers", w, *fit_flags], log)
    skipped = sum(r["status"] == "skipped" for r in json.loads((d / "results.json").read_text())["jobs"])
    print(f"rerun on the complete folder: {wall:.1f} s, {skipped} skipped", flush=True)
    return {"wall_s": round(wall, 2), "skipped": skipped, "s_per_job": round(wall / n, 3)}


def savings(out: dict, first_workers: int) -> None:
    """The per-photo overhead the warm workers save and the speed-ups, into ``out``."""
    b1 = out["batch"][str(first_workers)]
    mean = out["process_per_photo"]["mean_s"]
    out["overhead_saved_per_photo_s"] = round(mean - b1["wall_s_per_job"], 2)
    out["overhead_saved_per_photo_s_steady"] = round(mean - b1["job_wall_s_mean"], 2)
    ref = out["process_per_photo"]["fits_per_hour"]
    out["speedup"] = {**{k: round(v["fits_per_hour"] / ref, 2) for k, v in out["batch"].items()},
                      **{f"dask {k}": round(v["fits_per_hour"] / ref, 2) for k, v in out["dask"].items()}}
    print(f"per-photo overhead saved by warm workers ({first_workers} worker(s)): "
          f"{out['overhead_saved_per_photo_s']:.2f} s end to end, "
          f"{out['overhead_saved_per_photo_s_steady']:.2f} s per job once warm; "
          f"speed-up against one process per photo: {out['speedup']}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=12, help="jobs (photos), at least 12 for the issue's figures")
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument("--dask", default="", help="comma-separated worker counts of real Dask clusters on this "
                                               "machine (default: none; needs the dask extra)")
    ap.add_argument("--skip-per-photo", action="store_true", help="leave out the one-process-per-photo runs")
    ap.add_argument("--renderer", default="pbr", choices=("pbr", "phong"))
    ap.add_argument("--schedule", default=None, help="schedule TOML (default: the default schedule)")
    ap.add_argument("--iterations-scale", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0, help="seed of the synthetic faces")
    ap.add_argument("--json", default=None, help="write the figures here")
    ap.add_argument("--keep", default=None, help="work in this folder and keep it (default: a temporary one)")
    args = ap.parse_args(argv)
    workers = [int(w) for w in args.workers.split(",")]
    dask_workers = [int(w) for w in args.dask.split(",") if w.strip()]
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_batch_"))
    work.mkdir(parents=True, exist_ok=True)
    photos, log = work / "photos", work / "log.txt"
    fit_flags = ["--renderer", args.renderer, "--iterations-scale", args.iterations_scale, "--quiet"]
    if args.schedule:
        fit_flags += ["--schedule", args.schedule]
    run = benchkit.run_header()
    out: dict = {"n": args.n, "renderer": args.renderer, "schedule": args.schedule or "default",
                 "iterations_scale": args.iterations_scale, "cpu_count": run["cpus"],
                 "machine": run["platform"], "python": run["python"], "run": run}
    try:
        t0 = time.perf_counter()
        if not photos.exists() or len(list(photos.glob("*.png"))) != args.n:
            shutil.rmtree(photos, ignore_errors=True)
            photos.mkdir()
            make_photos(photos, args.n, args.seed)
        out["photos_s"] = round(time.perf_counter() - t0, 1)
        print(f"{args.n} synthetic photos in {photos} ({out['photos_s']} s)", flush=True)
        if not args.skip_per_photo:
            out["process_per_photo"] = run_per_photo(photos, work, args.n, fit_flags, log)
        out["batch"] = {str(w): run_batch(photos, work, args.n, w, fit_flags, log) for w in workers}
        out["dask"] = {str(w): run_dask(work, args.n, w, fit_flags, log) for w in dask_workers}
        out["resume"] = run_resume(photos, work, args.n, workers[-1], fit_flags, log)
        if "process_per_photo" in out:
            savings(out, workers[0])
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    if args.json:
        print(f"wrote {benchkit.write_result(args.json, out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
