"""Jobs from a manifest: a CSV file (``image,landmarks,person``) or a folder of images.

CSV: a header row naming the columns; ``image`` is required, ``landmarks`` and ``person``
may be absent or empty.  Rows with the same ``person`` form one multi-image fit (one job,
images in row order); an empty ``person`` makes the row a job of its own, named after the
image.  ``landmarks`` is a ``.pts`` file or ``auto``; empty means the ``landmarks``
default (``auto`` with ``--landmarks auto``, else the ``.pts`` file beside the image, with
the image's stem).  Relative paths are relative to the CSV file's folder.

Folder: every image directly inside it (``.png .jpg .jpeg .exr .tif .tiff .bmp .webp``,
hidden files left out, sorted by name) is a job of its own, with the ``.pts`` beside it or
detected landmarks (``--landmarks auto``).

Files are not opened here: a missing or broken image or landmark file fails its own job
(recorded, the others run).  A manifest that cannot be read is an
:class:`~mitsuface.io.errors.InputFileError`.
"""
from __future__ import annotations

import csv
import re
from pathlib import Path

from ..io.errors import InputFileError
from .jobs import Job

__all__ = ["read_manifest", "jobs_from_csv", "jobs_from_folder", "job_name", "IMAGE_SUFFIXES", "RESERVED_NAMES"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".exr", ".tif", ".tiff", ".bmp", ".webp")
RESERVED_NAMES = frozenset({"results.csv", "results.json", "report.html", "thumbnails"})
"""Names in the batch folder that are not job folders."""


def read_manifest(path, *, landmarks: str | None = None) -> list[Job]:
    """Jobs of a CSV manifest or a folder of images (see the module docstring).

    Args:
        landmarks: ``"auto"`` to detect the landmarks of every image without a ``.pts``
            given; None: the ``.pts`` beside each image.
    """
    p = Path(path)
    if p.is_dir():
        return jobs_from_folder(p, landmarks=landmarks)
    if not p.exists():
        raise InputFileError(p, "a CSV manifest (image,landmarks,person) or a folder of images", "no such file")
    return jobs_from_csv(p, landmarks=landmarks)


def _beside(image: Path, landmarks: str | None) -> str:
    return "auto" if landmarks == "auto" else str(image.with_suffix(".pts"))


def jobs_from_folder(folder, *, landmarks: str | None = None) -> list[Job]:
    folder = Path(folder)
    images = sorted(q for q in folder.iterdir()
                    if q.is_file() and not q.name.startswith(".") and q.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise InputFileError(folder, f"a folder with images ({' '.join(IMAGE_SUFFIXES)})", "no image in it")
    return _named([(img.stem, [str(img)], [_beside(img, landmarks)]) for img in images])


def jobs_from_csv(path, *, landmarks: str | None = None) -> list[Job]:
    path = Path(path)
    base = path.parent
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise InputFileError(path, "a UTF-8 CSV manifest", "binary or non-UTF-8 content") from None
    rows = list(csv.reader(text.splitlines()))
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise InputFileError(path, "a CSV manifest with a header row (image,landmarks,person)", "an empty file")
    header = [c.strip().lower() for c in rows[0]]
    if "image" not in header:
        raise InputFileError(path, "a header row naming an 'image' column (image,landmarks,person)",
                             f"columns {rows[0]}")
    unknown = sorted(set(header) - {"image", "landmarks", "person"})
    if unknown:
        raise InputFileError(path, "the columns image, landmarks, person", f"unknown column(s) {unknown}")
    col = {name: header.index(name) for name in ("image", "landmarks", "person") if name in header}
    groups: dict[str, tuple[list[str], list[str]]] = {}
    order: list[str] = []
    for line_no, r in enumerate(rows[1:], start=2):
        if len(r) > len(header):
            raise InputFileError(path, f"at most {len(header)} fields per row", f"{len(r)} on line {line_no}")
        cell = {k: (r[i].strip() if i < len(r) else "") for k, i in col.items()}
        if not cell["image"]:
            raise InputFileError(path, "an image path in every row", f"an empty 'image' on line {line_no}")
        img = Path(cell["image"])
        img = img if img.is_absolute() else base / img
        lm = cell.get("landmarks", "")
        if lm and lm != "auto":
            lm = str(Path(lm) if Path(lm).is_absolute() else base / lm)
        lm = lm or _beside(img, landmarks)
        person = cell.get("person", "")
        gkey = f"person:{person}" if person else f"row:{line_no}"
        if gkey not in groups:
            groups[gkey] = ([], [])
            order.append(gkey)
        groups[gkey][0].append(str(img))
        groups[gkey][1].append(lm)
    if not order:
        raise InputFileError(path, "at least one row after the header", "only the header")
    named = []
    for g in order:
        imgs, lms = groups[g]
        person = g.split(":", 1)[1] if g.startswith("person:") else ""
        named.append((person or Path(imgs[0]).stem, imgs, lms, person))
    return _named(named)


def job_name(label: str) -> str:
    """A folder name for a job: letters, digits, ``. _ -`` (others become ``_``), not hidden."""
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", label).strip("_") or "job"
    if name.startswith("."):
        name = "_" + name.lstrip(".")
    if name in RESERVED_NAMES:
        name = "job_" + name
    return name[:120]


def _named(entries) -> list[Job]:
    """Jobs with unique folder names (a clash gets ``_2``, ``_3``, ...)."""
    jobs, used = [], set()
    for e in entries:
        label, imgs, lms = e[0], e[1], e[2]
        person = e[3] if len(e) > 3 else label
        base = job_name(label)
        name, k = base, 2
        while name.lower() in used:
            name, k = f"{base}_{k}", k + 1
        used.add(name.lower())
        jobs.append(Job(name, tuple(imgs), tuple(lms), person))
    return jobs
