#!/usr/bin/env bash
# Speed of the fit, before and after a change, each beside the plain-Mitsuba floor, in one run.
#
#   bash scripts/bench_speed.sh BEFORE_CHECKOUT [N_FACES] [OUT_DIR]
#
# BEFORE_CHECKOUT is a second work tree of the code to compare with (e.g.
# `git worktree add /tmp/before <commit>`); both run with this checkout's .venv, each with
# PYTHONPATH set to its own checkout (the scripts import the package from the environment).  Prints
# and writes (OUT_DIR, default out/speed):
#   floor_{64,256}_*.txt         ../shared/bench/mitsuba_floor.py, before and after each part
#   render_{before,after}.json   scripts/bench_render.py (after: with --loop, the real iteration)
#   fit_{before,after}.json      scripts/bench_fit.py --renderer pbr --n N_FACES
#   real_{before,after}.json     scripts/bench_real.py (the real scan and einstein; needs ../shared
#                                beside each checkout), and the peak RSS of one `mitsuface fit`
#                                of the bundled photo (/usr/bin/time -v)
# The machine may be shared: compare ratios to the floor measured in the same run.
set -euo pipefail
BEFORE=$(cd "$1" && pwd)
N=${2:-20}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
OUT=$(mkdir -p "${3:-$ROOT/out/speed}" && cd "${3:-$ROOT/out/speed}" && pwd)
PY="$ROOT/.venv/bin/python"
FLOOR="$ROOT/../shared/bench/mitsuba_floor.py"
floor() {  # floor LABEL
  for r in 64 256; do "$PY" "$FLOOR" --res "$r" | tee "$OUT/floor_${r}_$1.txt" | tail -1; done
}
echo "== load $(cut -d' ' -f1-3 /proc/loadavg)"; floor start
echo "== bench_render, before"
(cd "$BEFORE" && PYTHONPATH="$BEFORE" "$PY" scripts/bench_render.py --res 64 256 --spp 2 4 --integrators direct --json "$OUT/render_before.json" | tail -8)
echo "== bench_render, after"
(cd "$ROOT" && PYTHONPATH="$ROOT" "$PY" scripts/bench_render.py --res 64 256 --spp 2 4 --integrators direct --loop --json "$OUT/render_after.json" | tail -14)
floor render
echo "== bench_fit, after ($N faces)"
(cd "$ROOT" && PYTHONPATH="$ROOT" "$PY" scripts/bench_fit.py --renderer pbr --n "$N" --json "$OUT/fit_after.json" | tail -12)
floor fit_after
echo "== bench_fit, before ($N faces)"
(cd "$BEFORE" && PYTHONPATH="$BEFORE" "$PY" scripts/bench_fit.py --renderer pbr --n "$N" --json "$OUT/fit_before.json" | tail -12)
floor fit_before
for side in after before; do
  dir=$ROOT; [ "$side" = before ] && dir=$BEFORE
  echo "== bench_real, $side"
  (cd "$dir" && PYTHONPATH="$dir" "$PY" scripts/bench_real.py --json "$OUT/real_$side.json" | tail -25)
  echo "== peak RSS of one mitsuface fit, $side"
  rm -rf "$OUT/rss_fit_$side"
  (cd "$dir" && PYTHONPATH="$dir" /usr/bin/time -v "$PY" -m mitsuface.cli fit mitsuface/data/astronaut.png \
     --landmarks mitsuface/data/astronaut.pts --out "$OUT/rss_fit_$side" 2>&1 | grep -E "Maximum resident|Elapsed")
done
floor real
echo "== load $(cut -d' ' -f1-3 /proc/loadavg)"
