"""Wall time of the whole ``mitsuface fit`` of the bundled photo, per phase, cold and warm,
beside the Mitsuba floor measured in the same run.

What a user waits for is the whole command: start-up (imports, the photo and its landmark
check, the model, the Mitsuba variant), the fit, and the outputs (meshes, texture, renders,
novel views, report).  For each checkout given (``--tree``, default this one) the script runs

1. **cold**: ``mitsuface fit mitsuface/data/astronaut.png --landmarks mitsuface/data/astronaut.pts``
   with an empty Dr.Jit kernel cache: Dr.Jit 1.5 keeps its compiled kernels in
   ``$DRJIT_CACHE_DIR`` (default ``~/.drjit``; ``DRJIT_CACHE_MAXSIZE`` caps it), so the
   run gets a fresh temporary folder there, as on a new machine;
2. **warm**: the same command ``--warm`` more times on that folder, now filled (the
   median is reported);

each in a fresh process (``PYTHONPATH`` = the checkout, so that its own package is
imported), with ``../shared/bench/mitsuba_floor.py`` before the first checkout and after
every one (the figures scale by the floor: the machine is shared).  Per run: the wall
time, the fit's own seconds (``summary.json``), the phases (``summary.json``'s
``phase_seconds``; what they leave of the wall time is reported as ``start-up and exit``),
the peak resident memory (``wait4``) and whether every file of the fit folder is there.

``--quality`` also scores the last warm run's novel views and the report's picture of the
reconstruction (its second tile) against a 1024-spp path-traced reference rendered from the
same fit folder (this checkout's :func:`mitsuface.render.relight.render_textured`, plain
path tracing), as the mean SSIM over the pictures and channels (sRGB, 8 bit, an 11-tap
Gaussian window of sigma 1.5, Wang et al. 2004).

Usage::

    .venv/bin/python scripts/bench_wall.py                                  # this checkout
    .venv/bin/python scripts/bench_wall.py --tree /tmp/speed-orig --tree . --quality --json out/wall.json
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import benchkit
import numpy as np

ROOT = benchkit.ROOT
FLOOR = ROOT.parent / "shared" / "bench" / "mitsuba_floor.py"
FLOOR_TARGET_MS = 140.0
"""The issue's targets are stated at this floor; times are scaled by floor / this."""


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def floor_ms() -> float:
    """One run of the Mitsuba floor (its last line: ``floor_ms X``)."""
    out = subprocess.run([sys.executable, str(FLOOR)], capture_output=True, text=True, check=True).stdout
    return float(out.strip().splitlines()[-1].split()[1])


def timed(cmd: list, env: dict, cwd: Path) -> dict:
    """Run ``cmd``; its wall time, exit status, peak RSS (its own, by ``wait4``) and stderr."""
    err = tempfile.TemporaryFile()
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=err)
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    err.seek(0)
    return {"wall_s": wall, "rc": p.returncode, "peak_rss_mb": ru.ru_maxrss / 1024.0,
            "stderr": err.read().decode(errors="replace")}


def fit_once(tree: Path, out: Path, cache: Path) -> dict:
    """One ``mitsuface fit`` of the bundled photo by the checkout ``tree`` with kernel cache ``cache``."""
    env = dict(os.environ, PYTHONPATH=str(tree), DRJIT_CACHE_DIR=str(cache))
    data = tree / "mitsuface" / "data"
    cmd = [sys.executable, "-m", "mitsuface.cli", "fit", str(data / "astronaut.png"), "--landmarks",
           str(data / "astronaut.pts"), "--out", str(out)]
    r = timed(cmd, env, tree)
    if r["rc"] != 0:
        raise RuntimeError(f"{tree}: mitsuface fit failed ({r['rc']}):\n{r['stderr'][-3000:]}")
    summary = json.loads((out / "summary.json").read_text())
    phases = dict(summary.get("phase_seconds", {}))
    r["fit_s"] = float(summary["seconds"])
    r["phases"] = phases
    r["untimed_s"] = r["wall_s"] - sum(phases.values())
    r["files"] = sorted(f.name for f in out.iterdir())
    r["kernel_cache_files"] = len(list(cache.iterdir()))
    return r


def run_tree(tree: Path, work: Path, warm: int) -> dict:
    """The cold run and ``warm`` warm runs of one checkout."""
    work.mkdir(parents=True, exist_ok=True)
    cache = Path(tempfile.mkdtemp(prefix="drjit-cache-", dir=work))
    cold = fit_once(tree, work / "fit_cold", cache)
    warms = []
    for i in range(warm):
        out = work / f"fit_warm_{i}"
        warms.append(fit_once(tree, out, cache))
    return {"tree": str(tree), "commit": _commit(tree), "cold": cold, "warm": warms,
            "last_fit": str(work / f"fit_warm_{warm - 1}") if warm else str(work / "fit_cold")}


def _commit(tree: Path) -> str:
    try:
        return subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True).stdout.strip() + (" (+ changes)" if subprocess.run(
            ["git", "-C", str(tree), "status", "--porcelain", "--untracked-files=no"], capture_output=True,
            text=True).stdout.strip() else "")
    except OSError:
        return "?"


def _median(rows: list[dict], key) -> float:
    vals = [key(r) for r in rows]
    return float(statistics.median(vals)) if vals else float("nan")


def table(res: dict, floor: float) -> list[str]:
    """Markdown rows: each phase cold and warm (median), and the wall time; scaled columns at
    the floor of :data:`FLOOR_TARGET_MS`."""
    s = FLOOR_TARGET_MS / floor
    cold, warms = res["cold"], res["warm"]
    names = list(dict.fromkeys(list(cold["phases"]) + [k for w in warms for k in w["phases"]]))
    lines = [f"| phase | cold (s) | warm (s) | cold at {FLOOR_TARGET_MS:.0f} ms (s) | warm at {FLOOR_TARGET_MS:.0f} ms (s) |",
             "|---|---|---|---|---|"]

    def row(name, c, w):
        lines.append(f"| {name} | {c:.2f} | {w:.2f} | {c * s:.2f} | {w * s:.2f} |")

    row("start-up and exit (untimed by the command)", cold["untimed_s"], _median(warms, lambda r: r["untimed_s"]))
    for n in names:
        row(n, cold["phases"].get(n, 0.0), _median(warms, lambda r: r["phases"].get(n, 0.0)))
    row("**wall**", cold["wall_s"], _median(warms, lambda r: r["wall_s"]))
    w_wall = _median(warms, lambda r: r["wall_s"])
    lines.append(f"| cold / warm wall | {cold['wall_s'] / w_wall:.2f}x | | | |")
    lines.append(f"| peak RSS (MB) | {cold['peak_rss_mb']:.0f} | {_median(warms, lambda r: r['peak_rss_mb']):.0f} | | |")
    return lines


# ------------------------------------------------------------------ quality
def quality(fit_dir: Path, spp: int = 1024) -> dict:
    """SSIM of the fit folder's novel views and of its report's reconstruction tile against
    a ``spp`` path-traced reference of the same fit (this checkout's renderer)."""
    from mitsuface.data import load_default_model
    from mitsuface.imaging import face_crop
    from mitsuface.io.image import read_image, to_srgb8
    from mitsuface.io.landmarks import read_pts
    from mitsuface.render.variant import choose_variant
    from mitsuface.results import report as rep
    from mitsuface.results.folder import read_fit_folder
    from mitsuface.results.write import OUTPUT_RESOLUTION, textured_views

    choose_variant("auto")
    model = load_default_model()
    fd = read_fit_folder(fit_dir, model, need_photo=True)
    p, photo = fd.params[0], fd.photos[0]
    h, w = photo.shape[:2]
    cam = p.camera.at_longer_side(min(OUTPUT_RESOLUTION, max(w, h)))
    lm = read_pts(fit_dir / "input_landmarks.pts", expected=68)
    box = face_crop(lm * cam.width_px / w, cam.width_px, cam.height_px)
    t0 = time.perf_counter()
    recon, views = textured_views(model, p, cam, box, fd.texture, fd.extra_colors, spp=spp, seed=12345,
                                  reference=True)
    ref_s = time.perf_counter() - t0
    T = rep.REPORT_TILE
    shown = np.asarray(read_image(fit_dir / "novel_views.png"))
    report = np.asarray(read_image(fit_dir / "report.png"))
    got = [shown[:, k * T:(k + 1) * T] for k in range(len(views))] + [report[:T, T:2 * T]]
    want = views + [rep._tile(recon[0] * recon[1][..., None], T)]
    scores = [benchkit.ssim_rgb(to_srgb8(g) / 255.0, to_srgb8(r) / 255.0) for g, r in zip(got, want)]
    return {"ssim_mean": float(np.mean(scores)), "ssim": [round(s, 4) for s in scores], "reference_spp": spp,
            "reference_s": round(ref_s, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", action="append", default=None,
                    help="a checkout to time (repeatable, timed in this order; default: this one)")
    ap.add_argument("--warm", type=int, default=2, help="warm runs per checkout (default 2; the median is shown)")
    ap.add_argument("--quality", action="store_true", help="also score the novel views against 1024 spp")
    ap.add_argument("--json", default=None, help="write every figure here")
    ap.add_argument("--keep", default=None, help="work in this folder and keep it (default: a temporary one)")
    a = ap.parse_args(argv)
    trees = [Path(t).resolve() for t in (a.tree or [str(ROOT)])]
    work = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="bench-wall-"))
    work.mkdir(parents=True, exist_ok=True)
    out = {"run": benchkit.run_header(), "machine_load_start": _load(), "floors_ms": [], "trees": []}
    try:
        out["floors_ms"].append(floor_ms())
        print(f"floor {out['floors_ms'][-1]:.1f} ms  (load {_load()})", flush=True)
        for i, tree in enumerate(trees):
            res = run_tree(tree, work / f"tree_{i}", a.warm)
            out["floors_ms"].append(floor_ms())
            f = 0.5 * (out["floors_ms"][-2] + out["floors_ms"][-1])
            res["floor_ms"] = f
            if a.quality:
                res["quality"] = quality(Path(res["last_fit"]))
            out["trees"].append(res)
            print(f"\n## {tree} ({res['commit']}), floor {f:.1f} ms (before {out['floors_ms'][-2]:.1f}, after "
                  f"{out['floors_ms'][-1]:.1f}), load {_load()}")
            print("\n".join(table(res, f)))
            fit_w = _median(res["warm"], lambda r: r["fit_s"])
            print(f"fit (summary seconds): cold {res['cold']['fit_s']:.2f} s, warm {fit_w:.2f} s "
                  f"({fit_w * FLOOR_TARGET_MS / f:.2f} s at {FLOOR_TARGET_MS:.0f} ms); files "
                  f"{len(res['cold']['files'])}")
            if a.quality:
                q = res["quality"]
                print(f"novel views + reconstruction tile vs {q['reference_spp']} spp: SSIM {q['ssim_mean']:.4f} "
                      f"{q['ssim']}")
            sys.stdout.flush()
    finally:
        out["machine_load_end"] = _load()
        if a.json:
            for t in out["trees"]:
                for r in [t["cold"], *t["warm"]]:
                    r["stderr"] = r["stderr"][-2000:]
            benchkit.write_result(a.json, out)
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
