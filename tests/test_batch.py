"""``mitsuface fit-batch`` / ``fit_batch``: real fits in real worker processes.

The dataset is made of crops of the bundled portrait (each with its own .pts), one of them a
two-photo person, plus a corrupt image.  Every fit uses a one-stage 6-iteration schedule,
the Phong renderer, 1 spp and ``--deterministic``, so that a fit in a warm batch worker,
on a Dask worker and in a fresh ``mitsuface fit`` process must give the same parameters.
"""
from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import QUICK_COARSE_STAGE, run_cli
from PIL import Image

from mitsuface.data import data_path, default_model_path

pytestmark = pytest.mark.skipif(not default_model_path().exists(), reason="default model not built")

SCHEDULE = QUICK_COARSE_STAGE
FIT_FLAGS = ["--renderer", "phong", "--spp", "1", "--deterministic"]
CROPS = {"a": (0, 0, 512, 512), "b": (100, 20, 356, 276), "c": (120, 0, 340, 220), "e": (80, 40, 400, 360)}
GOOD_JOBS = {"alpha": ["a"], "beta": ["b", "c"], "e": ["e"]}
"""Job name -> its photos (beta: one person, two photos)."""
CHROMIUM = Path("/usr/bin/chromium")


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "mitsuface.cli", *map(str, args)]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Photos, landmarks, the schedule, a CSV manifest and the sequential reference fits."""
    from mitsuface.io.landmarks import read_pts, write_pts

    d = tmp_path_factory.mktemp("batch")
    photos = d / "photos"
    photos.mkdir()
    im = Image.open(data_path("astronaut.png")).convert("RGB")
    lm = read_pts(data_path("astronaut.pts"))
    for name, (x0, y0, x1, y1) in CROPS.items():
        s = 256.0 / (x1 - x0)
        im.crop((x0, y0, x1, y1)).resize((256, 256), Image.LANCZOS).save(photos / f"{name}.png")
        write_pts(photos / f"{name}.pts", (lm - [x0, y0]) * s)
    (photos / "d.png").write_bytes(b"\x89PNG\r\n\x1a\n" + os.urandom(300))  # corrupt
    shutil.copy(photos / "a.pts", photos / "d.pts")
    sched = d / "quick.toml"
    sched.write_text(SCHEDULE)
    manifest = d / "manifest.csv"
    with open(manifest, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "landmarks", "person"])
        w.writerow(["photos/a.png", "photos/a.pts", "alpha"])
        w.writerow(["photos/b.png", "photos/b.pts", "beta"])
        w.writerow(["photos/d.png", "photos/d.pts", "delta"])
        w.writerow(["photos/c.png", "photos/c.pts", "beta"])
        w.writerow(["photos/e.png", "", ""])  # .pts beside it; its own job, named after the image
    refs = {}
    for job, names in GOOD_JOBS.items():
        out = d / "ref" / job
        run_cli("fit", *[photos / f"{n}.png" for n in names], "--landmarks", *[photos / f"{n}.pts" for n in names],
                "--schedule", sched, *FIT_FLAGS, "--quiet", "--out", out)
        refs[job] = out
    return {"dir": d, "photos": photos, "schedule": sched, "manifest": manifest, "refs": refs}


def _params(folder: Path, i: int = 0):
    from mitsuface.params import RenderParameters

    return RenderParameters.load(folder / f"params{'' if i == 0 else f'_{i}'}.json")


def assert_same_fits(out: Path, refs: dict) -> None:
    """Every good job's parameters equal the sequential fit's (deterministic mode: to float precision)."""
    for job, names in GOOD_JOBS.items():
        for i in range(len(names)):
            a, b = _params(out / job, i), _params(refs[job], i)
            for field in ("shape", "expression", "color"):
                np.testing.assert_allclose(getattr(a.coefficients, field), getattr(b.coefficients, field),
                                           rtol=1e-5, atol=1e-5, err_msg=f"{job} image {i} {field}")
            np.testing.assert_allclose(a.pose.translation_mm, b.pose.translation_mm, atol=1e-3)
            np.testing.assert_allclose([a.pose.azimuth_rad, a.pose.elevation_rad, a.pose.roll_rad],
                                       [b.pose.azimuth_rad, b.pose.elevation_rad, b.pose.roll_rad], atol=1e-6)


def _results(out: Path) -> dict[str, dict]:
    doc = json.loads((out / "results.json").read_text())
    assert doc["format"] == "mitsuface-batch-results" and doc["model_id"].startswith("ict-face")
    return {r["job"]: r for r in doc["jobs"]}


def _kill_when_running(out: Path, job: str, sig=signal.SIGKILL, timeout: float = 300.0,
                       proc: subprocess.Popen | None = None) -> int:
    """SIGKILL the worker process that runs ``job`` (read from its running marker); its pid."""
    marker = out / ".mitsuface-batch" / "running" / f"{job}.json"
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"fit-batch ended before {job} started:\n{proc.stderr.read()}")
        try:
            pid = json.loads(marker.read_text())["pid"]
        except (OSError, ValueError, KeyError):
            time.sleep(0.02)
            continue
        os.kill(pid, sig)
        return pid
    raise AssertionError(f"job {job} never started")


def _no_temporaries(out: Path) -> None:
    left = [p.name for p in out.iterdir() if p.name.startswith(".") and (".new." in p.name or ".old." in p.name)]
    assert not left, left


@pytest.fixture(scope="module")
def local_run(data):
    """The CLI on the local pool (2 workers); alpha's worker is SIGKILLed mid-fit."""
    out = data["dir"] / "local"
    proc = subprocess.Popen(_cli("fit-batch", data["manifest"], "--out", out, "--workers", 2, "--schedule",
                                 data["schedule"], *FIT_FLAGS), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    killed = _kill_when_running(out, "alpha", proc=proc)
    stdout, stderr = proc.communicate(timeout=600)
    return {"out": out, "rc": proc.returncode, "stdout": stdout, "stderr": stderr, "killed": killed}


@pytest.mark.slow
def test_local_pool_matches_sequential_fits_and_survives_a_killed_worker_and_a_corrupt_photo(data, local_run):
    out, rc, stderr = local_run["out"], local_run["rc"], local_run["stderr"]
    assert rc == 1, stderr  # some job failed
    res = _results(out)
    assert set(res) == {"alpha", "beta", "delta", "e"}
    assert res["delta"]["status"] == "failed" and "d.png" in res["delta"]["error"]
    assert res["delta"]["attempts"] == 1  # bad input: recorded, not retried
    assert not (out / "delta").exists()
    alpha = res["alpha"]
    assert alpha["status"] == "done" and alpha["attempts"] == 2, alpha
    assert f"worker process {local_run['killed']} died" in alpha["errors"][0]
    for job in GOOD_JOBS:
        assert res[job]["status"] == "done", res[job]
        assert res[job]["landmark_error_px"] < 25 and np.isfinite(res[job]["final_energy"])
        assert res[job]["terms"] and res[job]["model_id"] == res["alpha"]["model_id"]
        assert (out / job / "job.json").is_file() and (out / job / "report.png").is_file()
        assert (out / "thumbnails" / f"{job}.png").is_file()
    assert len(res["beta"]["images"]) == 2 and (out / "beta" / "params_1.json").is_file()
    assert_same_fits(out, data["refs"])
    _no_temporaries(out)
    assert not any((out / ".mitsuface-batch" / "running").glob("*.json"))
    # the progress line: plain lines (stderr is not a terminal) with the counts and the rate
    assert "finished: 3 done, 1 failed, 0 running, 0 skipped" in stderr and "fits/h" in stderr
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert [r["job"] for r in rows] == ["alpha", "beta", "delta", "e"]
    assert float(rows[0]["landmark_error_px"]) == pytest.approx(alpha["landmark_error_px"])
    assert json.loads(rows[0]["options"])["seed"] == 0


@pytest.mark.slow
def test_a_rerun_skips_complete_jobs_and_checks_their_key(data, local_run):
    """The rerun goes to a Dask scheduler by its address (``--scheduler tcp://...``): only delta runs."""
    distributed = pytest.importorskip("distributed")
    from mitsuface.batch.jobs import is_complete, job_key
    from mitsuface.batch.manifest import read_manifest
    from mitsuface.results.run import FitOptions

    out = local_run["out"]
    before = {j: (out / j / "job.json").stat().st_mtime_ns for j in GOOD_JOBS}
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        r = run_cli("fit-batch", data["manifest"], "--out", out, "--scheduler", cluster.scheduler_address,
                    "--schedule", data["schedule"], *FIT_FLAGS, check=False)
    assert r.returncode == 1, r.stderr  # delta still fails
    res = _results(out)
    assert json.loads((out / "results.json").read_text())["executor"] == "dask"
    assert {j: res[j]["status"] for j in res} == {"alpha": "skipped", "beta": "skipped", "e": "skipped",
                                                  "delta": "failed"}
    assert {j: (out / j / "job.json").stat().st_mtime_ns for j in GOOD_JOBS} == before
    assert res["alpha"]["landmark_error_px"] is not None  # figures carried over from job.json
    # what makes a result stale: other options, another input, a damaged output
    jobs = {j.name: j for j in read_manifest(data["manifest"])}
    doc = json.loads((out / "alpha" / "job.json").read_text())
    key = doc["key"]
    assert is_complete(out / "alpha", key)
    other = dict(key, options={**key["options"], "seed": 1})
    assert not is_complete(out / "alpha", other)
    from mitsuface.batch.coordinator import _model_id
    from mitsuface.results.run import fit_schedule

    opts = FitOptions(schedule=str(data["schedule"]), renderer="phong", spp=1, deterministic=True)
    assert job_key(jobs["alpha"], _model_id(None), opts.key(fit_schedule(opts))) == key
    assert not is_complete(out / "alpha", dict(key, inputs=[{**key["inputs"][0], "image_sha256": "0" * 64}]))


@pytest.mark.slow
def test_dask_cluster_matches_sequential_fits_and_records_a_killed_worker(data, tmp_path):
    distributed = pytest.importorskip("distributed")
    from mitsuface.batch.coordinator import FitOptions, fit_batch
    from mitsuface.batch.manifest import read_manifest

    jobs = read_manifest(data["manifest"])
    opts = FitOptions(schedule=str(data["schedule"]), renderer="phong", spp=1, deterministic=True)
    out = tmp_path / "dask"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        import threading

        killed = []
        t = threading.Thread(target=lambda: killed.append(_kill_when_running(out, "beta")), daemon=True)
        t.start()
        res = fit_batch(jobs, out, options=opts, executor=client, progress=False)
        t.join(5)
    rows = {r["job"]: r for r in res.rows}
    assert res.counts == {"done": 3, "skipped": 0, "failed": 1, "not run": 0}, rows
    assert rows["delta"]["status"] == "failed" and "d.png" in rows["delta"]["error"]
    assert killed and rows["beta"]["attempts"] == 2, rows["beta"]
    assert f":{killed[0]} died while fitting" in rows["beta"]["errors"][0]
    assert_same_fits(out, data["refs"])
    assert _results(out)["e"]["status"] == "done"
    _no_temporaries(out)


@pytest.mark.slow
def test_ctrl_c_leaves_complete_results_and_the_rerun_does_only_the_missing_jobs(data, tmp_path):
    out = tmp_path / "interrupted"
    args = ["--out", out, "--workers", 1, "--schedule", data["schedule"], *FIT_FLAGS]
    # Ctrl-C at a terminal: SIGINT to the whole process group (coordinator and workers)
    proc = subprocess.Popen(_cli("fit-batch", data["manifest"], *args), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    marker = out / ".mitsuface-batch" / "running" / "beta.json"
    t0 = time.monotonic()
    while not marker.exists():  # alpha is complete, beta is being fitted
        assert proc.poll() is None and time.monotonic() - t0 < 300, proc.stderr.read() if proc.poll() else "timeout"
        time.sleep(0.02)
    time.sleep(1.0)
    os.killpg(proc.pid, signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "stopped by SIGINT" in stderr and "Traceback" not in stderr
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == \
        ["alpha", "report.html", "results.csv", "results.json", "thumbnails"]
    _no_temporaries(out)
    res = _results(out)
    assert res["alpha"]["status"] == "done" and res["beta"]["status"] == "not run"
    alpha_doc = (out / "alpha" / "job.json").read_bytes()
    r = run_cli("fit-batch", data["manifest"], *args, check=False)
    assert r.returncode == 1, r.stderr
    res = _results(out)
    assert {j: res[j]["status"] for j in res} == {"alpha": "skipped", "beta": "done", "e": "done", "delta": "failed"}
    assert (out / "alpha" / "job.json").read_bytes() == alpha_doc
    assert_same_fits(out, data["refs"])


# ------------------------------------------------------------------ a real cluster: its own processes, another folder
def _env() -> dict:
    """This process's environment for processes that run in other folders: PYTHONPATH (if set, e.g. to a
    checkout) made absolute; with an installed mitsuface it stays unset."""
    env = dict(os.environ)
    if env.get("PYTHONPATH"):
        env["PYTHONPATH"] = os.pathsep.join(os.path.abspath(p) for p in env["PYTHONPATH"].split(os.pathsep) if p)
    return env


def _dask_script() -> str:
    """The ``dask`` console script of the installed ``dask`` extra (beside this Python, else on PATH)."""
    pytest.importorskip("distributed")
    beside = Path(sys.executable).parent / "dask"
    found = str(beside) if beside.is_file() else shutil.which("dask")
    if not found:
        pytest.skip("needs the dask console script (the mitsuface[dask] extra)")
    return found


class RealCluster:
    """``dask scheduler`` and ``dask worker`` s as processes of their own, in ``folder`` (not the
    test's working folder), on 127.0.0.1 with a port the system chose."""

    def __init__(self, folder: Path) -> None:
        self.folder, self.dask, self.procs = folder, _dask_script(), {}
        folder.mkdir(parents=True, exist_ok=True)
        info = folder / "scheduler.json"
        self._start("scheduler", [self.dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                  "--scheduler-file", str(info)])
        t0 = time.monotonic()
        while not info.is_file() or "address" not in info.read_text():
            self._alive("scheduler")
            assert time.monotonic() - t0 < 60, "dask scheduler did not start"
            time.sleep(0.1)
        time.sleep(0.2)
        self.address = json.loads(info.read_text())["address"]
        assert self.address.startswith("tcp://127.0.0.1:"), self.address

    def _start(self, name: str, cmd: list[str]) -> None:
        log = open(self.folder / f"{name}.log", "w")
        self.procs[name] = subprocess.Popen(cmd, cwd=self.folder, env=_env(), stdout=log, stderr=subprocess.STDOUT,
                                            start_new_session=True)

    def _alive(self, name: str) -> None:
        if self.procs[name].poll() is not None:
            raise AssertionError(f"{name} ended:\n{(self.folder / f'{name}.log').read_text()[-3000:]}")

    def add_worker(self, name: str, hide: Path | None = None) -> dict:
        """Start a worker (``hide``: in a mount namespace of its own with an empty tmpfs over that
        folder, as a machine without the shared file system); its scheduler entry once registered."""
        import distributed

        cmd = [self.dask, "worker", self.address, "--nthreads", "1", "--no-dashboard", "--name", name,
               "--death-timeout", "60"]
        if hide is not None:
            cmd = ["unshare", "-m", "sh", "-c", 'mount -t tmpfs none "$0" && exec "$@"', str(hide), *cmd]
        self._start(name, cmd)
        with distributed.Client(self.address, timeout="30s") as client:
            t0 = time.monotonic()
            while True:
                self._alive(name)
                found = [(a, w) for a, w in client.scheduler_info()["workers"].items() if str(w.get("name")) == name]
                if found:
                    addr = found[0][0]
                    return {"address": addr, "pid": client.run(os.getpid, workers=[addr])[addr]}
                assert time.monotonic() - t0 < 120, f"worker {name} did not register"
                time.sleep(0.2)

    def stop(self, name: str) -> None:
        p = self.procs.pop(name)
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)  # the worker's nanny stops its worker process
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)

    def close(self) -> None:
        for name in [n for n in self.procs if n != "scheduler"] + ["scheduler"]:
            self.stop(name)


def _hiding_works(folder: Path) -> bool:
    """Whether this process may start one with its own mount namespace (``unshare -m``, root)."""
    if not shutil.which("unshare"):
        return False
    folder.mkdir(exist_ok=True)
    r = subprocess.run(["unshare", "-m", "sh", "-c", 'mount -t tmpfs none "$0"', str(folder)], capture_output=True)
    return r.returncode == 0


@pytest.fixture(scope="module")
def real_cluster(tmp_path_factory):
    cluster = RealCluster(tmp_path_factory.mktemp("cluster"))
    try:
        cluster.add_worker("seeing")
        yield cluster
    finally:
        cluster.close()


def _fit_batch_in(folder: Path, *args) -> subprocess.CompletedProcess:
    """``mitsuface fit-batch ARGS`` run in ``folder`` (so that relative paths are relative to it)."""
    return subprocess.run(_cli("fit-batch", *args), cwd=folder, env=_env(), capture_output=True, text=True,
                          timeout=600)


@pytest.mark.slow
def test_real_cluster_fits_a_manifest_given_by_relative_paths(data, local_run, real_cluster):
    """The coordinator runs in the data folder, the cluster in another: every path it hands out is absolute."""
    d = data["dir"]
    assert real_cluster.folder != d and Path.cwd() != d
    (d / "good.csv").write_text("image,landmarks,person\nphotos/a.png,photos/a.pts,alpha\n"
                                "photos/b.png,photos/b.pts,beta\nphotos/c.png,photos/c.pts,beta\nphotos/e.png,,\n")
    r = _fit_batch_in(d, "good.csv", "--out", "on_cluster", "--scheduler", real_cluster.address,
                      "--schedule", data["schedule"].name, *FIT_FLAGS)
    assert r.returncode == 0, r.stderr
    out = d / "on_cluster"
    res = _results(out)
    assert {j: res[j]["status"] for j in res} == {j: "done" for j in GOOD_JOBS}
    assert json.loads((out / "results.json").read_text())["executor"] == "dask"
    assert res["beta"]["images"] == [str(data["photos"] / "b.png"), str(data["photos"] / "c.png")]
    assert_same_fits(out, {j: local_run["out"] / j for j in GOOD_JOBS})  # the local pool's results
    _no_temporaries(out)


@pytest.mark.slow
def test_real_cluster_refuses_a_worker_that_cannot_see_the_inputs(data, real_cluster, tmp_path):
    if not _hiding_works(tmp_path / "probe"):
        pytest.skip("needs unshare -m and mount (root) to start a worker that does not see the photos")
    hidden = real_cluster.add_worker("hidden", hide=data["photos"])
    try:
        r = _fit_batch_in(data["dir"], "manifest.csv", "--out", "refused", "--scheduler", real_cluster.address,
                          "--schedule", data["schedule"].name, *FIT_FLAGS)
    finally:
        real_cluster.stop("hidden")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("mitsuface: error: worker ") and f":{hidden['pid']} ({hidden['address']})" in lines[0]
    assert f"expected to read {data['photos'] / 'a.png'} (photo 1 of job alpha)" in lines[0], lines[0]
    assert "found no such file" in lines[0]
    assert not (data["dir"] / "refused").exists()  # nothing marked failed, no folder left


def test_probe_says_what_a_worker_finds_and_paths_are_made_absolute(tmp_path, monkeypatch):
    from mitsuface.batch.executors import WorkerAccessError, WorkerMismatchError, check_access
    from mitsuface.batch.jobs import Job
    from mitsuface.batch.worker import probe
    from mitsuface.results.run import FitOptions

    (tmp_path / "a.png").write_bytes(b"x")
    (tmp_path / "f").write_text("")
    rep = probe([str(tmp_path / "a.png"), str(tmp_path / "gone.png"), str(tmp_path)], str(tmp_path))
    assert rep["pid"] == os.getpid() and list(tmp_path.glob(".mitsuface-probe-*")) == []
    assert [(p["path"], p["found"]) for p in rep["problems"]] == [(str(tmp_path / "gone.png"), "no such file"),
                                                                 (str(tmp_path), "a folder")]
    assert probe([], str(tmp_path / "none"))["problems"][0]["found"] == "no such folder"
    assert probe([], str(tmp_path / "f"))["problems"][0]["found"] == "a file, not a folder"
    check_access([probe([str(tmp_path / "a.png")], str(tmp_path))], {})
    with pytest.raises(WorkerAccessError, match=r"worker h:7 \(tcp://x:1\): expected to read /p/a.png \(photo 1 "
                                                r"of job a\) .*found no such file") as e:
        check_access([{"host": "h", "pid": 7, "address": "tcp://x:1",
                       "problems": [{"path": "/p/a.png", "access": "read", "found": "no such file"}]}],
                     {"/p/a.png": "photo 1 of job a"})
    assert isinstance(e.value, WorkerMismatchError)  # the CLI: exit status 2, one line
    monkeypatch.chdir(tmp_path)
    job = Job("a", ("in/a.png",), ("in/a.pts",)).absolute()
    assert job.images == (str(tmp_path / "in/a.png"),) and job.landmarks == (str(tmp_path / "in/a.pts"),)
    assert Job("a", ("/x/a.png",), ("auto",)).absolute().landmarks == ("auto",)
    o = FitOptions(schedule="s.toml", model="m.npz").absolute()
    assert (o.schedule, o.model) == (str(tmp_path / "s.toml"), str(tmp_path / "m.npz"))
    assert FitOptions().absolute() == FitOptions() and FitOptions(model="default").absolute().model == "default"


def test_report_html_renders_in_headless_chromium(local_run, tmp_path):
    if not CHROMIUM.exists():
        pytest.skip(f"needs {CHROMIUM} (Debian package chromium) for the browser check")
    page = local_run["out"] / "report.html"
    text = page.read_text()
    assert 'src="thumbnails/alpha.png"' in text and 'href="alpha/report.png"' in text and "file://" not in text
    shot = tmp_path / "shot.png"
    r = subprocess.run([str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                        "--no-first-run", "--disable-background-networking", "--disable-component-update",
                        "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}",
                        "--window-size=1200,900", page.as_uri()], capture_output=True, text=True, timeout=120)
    assert shot.is_file(), r.stderr
    img = np.asarray(Image.open(shot).convert("RGB"), np.float32)
    assert img.shape == (900, 1200, 3)
    assert img.std() > 20  # not blank
    # the thumbnails were loaded: the photos' skin tones appear (a page of text alone is grey on white)
    r_, b_ = img[..., 0], img[..., 2]
    assert ((r_ - b_ > 40) & (r_ > 120)).mean() > 0.01


def test_manifest_forms_and_bad_manifests(tmp_path):
    from mitsuface.batch.executors import WorkerMismatchError, check_identities
    from mitsuface.batch.manifest import read_manifest
    from mitsuface.io.errors import InputFileError

    (tmp_path / "x y.png").write_bytes(b"")
    (tmp_path / "z.JPG").write_bytes(b"")
    (tmp_path / ".hidden.png").write_bytes(b"")
    (tmp_path / "notes.txt").write_text("")
    jobs = read_manifest(tmp_path)
    assert [(j.name, Path(j.landmarks[0]).name) for j in jobs] == [("x_y", "x y.pts"), ("z", "z.pts")]
    assert read_manifest(tmp_path, landmarks="auto")[0].landmarks == ("auto",)
    m = tmp_path / "m.csv"
    m.write_text("image,person\nx y.png,results.csv\nz.JPG,\n/abs/q.png,results.csv\n")
    jobs = read_manifest(m)
    assert [j.name for j in jobs] == ["job_results.csv", "z"]
    assert jobs[0].images == (str(tmp_path / "x y.png"), "/abs/q.png")
    for text, what in (("", "empty"), ("photo,pts\n", "'image' column"), ("image,colour\na.png,red\n", "colour"),
                       ("image\n", "only the header"), ("image,person\n,p\n", "line 2")):
        m.write_text(text)
        with pytest.raises(InputFileError, match=what):
            read_manifest(m)
    r = run_cli("fit-batch", tmp_path / "missing.csv", "--out", tmp_path / "o", check=False)
    assert r.returncode == 2 and "missing.csv" in r.stderr and "Traceback" not in r.stderr
    r = run_cli("fit-batch", tmp_path, "--out", tmp_path / "o", "--workers", 0, check=False)
    assert r.returncode == 2 and "--workers" in r.stderr
    ident = {"mitsuface": "0.1.0", "code": "c", "model_id": "m", "variant": "llvm_ad_rgb", "mitsuba": "3.9.1",
             "drjit": "1.5.0", "host": "h", "pid": 1}
    assert check_identities([ident, dict(ident, pid=2)], {"model_id": "m"})["variant"] == "llvm_ad_rgb"
    with pytest.raises(WorkerMismatchError, match="h:2: expected variant llvm_ad_rgb"):
        check_identities([ident, dict(ident, pid=2, variant="cuda_ad_rgb")], {})
    with pytest.raises(WorkerMismatchError, match="expected model_id other"):
        check_identities([ident], {"model_id": "other"})
