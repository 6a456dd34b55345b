"""The batch's results: ``results.csv``, ``results.json``, ``thumbnails/`` and ``report.html``.

One row per job: its status (``done``, ``skipped`` -- complete from an earlier run --,
``failed`` or ``not run`` after an interruption), attempts and their errors, fit time,
final energy and its terms, mean landmark error, model id and the fit options.
``report.html`` shows a grid of small PNG copies of each fit's ``report.png`` (linked to
the full picture) and the table; every link is relative, so the folder can be moved or
served as it is.  Every file is written atomically.
"""
from __future__ import annotations

import csv
import html
import io
import json
import math
from pathlib import Path

__all__ = ["write_results", "write_thumbnail", "RESULTS_FORMAT", "THUMB_WIDTH"]

RESULTS_FORMAT = "mitsuface-batch-results"
RESULTS_VERSION = 1
THUMB_WIDTH = 384
"""Width of the thumbnails (px); the report pictures are 1024 px wide."""

_BASE_COLUMNS = ("job", "status", "attempts", "images", "seconds", "wall_s", "final_energy",
                 "landmark_error_px", "model_id", "worker", "error")


def _num(v):
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v


def write_thumbnail(report_png: Path, thumb: Path, width: int = THUMB_WIDTH) -> bool:
    """A small PNG copy of ``report_png`` (kept if already newer); False if there is no picture."""
    from PIL import Image

    from ..io.atomic import atomic_output

    if not report_png.is_file():
        return False
    if thumb.is_file() and thumb.stat().st_mtime >= report_png.stat().st_mtime:
        return True
    with Image.open(report_png) as im:
        im = im.convert("RGB")
        h = max(1, round(im.height * width / im.width))
        small = im.resize((width, h), Image.LANCZOS)
    with atomic_output(thumb, suffix=".png") as tmp:
        small.save(tmp, format="PNG", optimize=True)
    return True


def _csv_text(rows: list[dict]) -> str:
    terms = sorted({t for r in rows for t in (r.get("terms") or {})})
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(_BASE_COLUMNS) + [f"E_{t}" for t in terms] + ["options"])
    for r in rows:
        base = [r.get("job"), r.get("status"), r.get("attempts"), ";".join(r.get("images") or []),
                _num(r.get("seconds")), _num(r.get("wall_s")), _num(r.get("final_energy")),
                _num(r.get("landmark_error_px")), r.get("model_id"), r.get("worker"), r.get("error") or ""]
        tv = [_num((r.get("terms") or {}).get(t)) for t in terms]
        w.writerow(["" if v is None else v for v in base + tv] + [json.dumps(r.get("options"), sort_keys=True)])
    return buf.getvalue()


def _fmt(v, spec: str) -> str:
    v = _num(v)
    return "" if v is None else format(v, spec)


def _html(rows: list[dict], meta: dict, thumbs: dict[str, str]) -> str:
    esc = html.escape
    counts = meta.get("counts", {})
    tiles = []
    for r in rows:
        if r["job"] not in thumbs:
            continue
        cap = f"{esc(r['job'])} &middot; {_fmt(r.get('landmark_error_px'), '.2f')} px &middot; " \
              f"{_fmt(r.get('seconds'), '.1f')} s"
        tiles.append(f'<figure><a href="{esc(r["job"])}/report.png"><img src="{esc(thumbs[r["job"]])}" '
                     f'alt="report of {esc(r["job"])}" width="{THUMB_WIDTH}"></a><figcaption>{cap}</figcaption>'
                     "</figure>")
    terms = sorted({t for r in rows for t in (r.get("terms") or {})})
    head = "".join(f"<th>{esc(h)}</th>" for h in ["job", "status", "attempts", "seconds", "final energy",
                                                   "landmark error (px)"] + [f"E_{t}" for t in terms]
                   + ["worker", "error"])
    body = []
    for r in rows:
        name = esc(r["job"])
        link = f'<a href="{name}/">{name}</a>' if r["status"] in ("done", "skipped") else name
        cells = [link, esc(r["status"]), str(r.get("attempts", 0)), _fmt(r.get("seconds"), ".1f"),
                 _fmt(r.get("final_energy"), ".2f"), _fmt(r.get("landmark_error_px"), ".2f")]
        cells += [_fmt((r.get("terms") or {}).get(t), ".3g") for t in terms]
        cells += [esc(str(r.get("worker") or "")), esc(r.get("error") or "")]
        body.append(f'<tr class="{esc(r["status"].replace(" ", "-"))}">' + "".join(f"<td>{c}</td>" for c in cells)
                    + "</tr>")
    opts = esc(json.dumps(meta.get("options"), sort_keys=True, indent=1))
    summary = ", ".join(f"{v} {esc(k)}" for k, v in counts.items())
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>mitsuface fit-batch: {esc(meta.get('folder', ''))}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; color: #222; background: #fafafa; }}
.grid {{ display: flex; flex-wrap: wrap; gap: 12px; }}
figure {{ margin: 0; background: #fff; padding: 6px; border: 1px solid #ddd; }}
figure img {{ display: block; height: auto; }}
figcaption {{ font-size: 13px; padding-top: 4px; }}
table {{ border-collapse: collapse; margin-top: 1.5em; font-size: 13px; background: #fff; }}
th, td {{ border: 1px solid #ccc; padding: 3px 7px; text-align: right; }}
th {{ background: #eee; }}
td:first-child, td:nth-child(2), td:last-child {{ text-align: left; }}
td:last-child {{ max-width: 32em; overflow-wrap: anywhere; }}
.table {{ overflow-x: auto; }}
tr.failed td {{ background: #fde2e2; }}
tr.not-run td {{ color: #888; }}
code {{ font-size: 12px; }}
</style></head><body>
<h1>mitsuface fit-batch</h1>
<p>{summary}. Model <code>{esc(str(meta.get('model_id')))}</code>, mitsuface {esc(str(meta.get('mitsuface')))},
variant {esc(str(meta.get('variant')))}, executor {esc(str(meta.get('executor')))}.</p>
<details><summary>Fit options (the same for every job)</summary><pre>{opts}</pre></details>
<div class="grid">
{chr(10).join(tiles) or '<p>No finished fit.</p>'}
</div>
<div class="table"><table><thead><tr>{head}</tr></thead><tbody>
{chr(10).join(body)}
</tbody></table></div>
</body></html>
"""


def write_results(out, rows: list[dict], meta: dict) -> dict[str, Path]:
    """Write the results files of batch folder ``out``; name -> path."""
    from ..io.atomic import atomic_output

    out = Path(out)
    thumbs = {}
    for r in rows:
        if r["status"] in ("done", "skipped"):
            t = out / "thumbnails" / f"{r['job']}.png"
            if write_thumbnail(out / r["job"] / "report.png", t):
                thumbs[r["job"]] = f"thumbnails/{r['job']}.png"
    doc = {"format": RESULTS_FORMAT, "version": RESULTS_VERSION, **meta, "jobs": rows}
    files = {"results.json": json.dumps(doc, indent=1), "results.csv": _csv_text(rows),
             "report.html": _html(rows, meta, thumbs)}
    written = {}
    for name, text in files.items():
        with atomic_output(out / name) as tmp:
            tmp.write_text(text, encoding="utf-8")
        written[name] = out / name
    return written
