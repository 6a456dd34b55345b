"""Fit options, jobs, one fit written into its folder, and when a job's result is still valid.

:func:`fit_and_write` is the one place that fits photos and writes the result folder
(``mitsuface fit`` and every batch job run it).  A batch job writes ``job.json`` inside the
same atomic step as the other outputs (:func:`mitsuface.io.atomic.atomic_folder`), so a
job folder either holds a complete result with its ``job.json`` or does not exist.  A
rerun skips a job when :func:`is_complete` finds its folder complete and its key -- model
id, fit options (the schedule in full) and the SHA-256 of every input file -- unchanged.
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..validate import sha256_file

__all__ = ["FitOptions", "Job", "fit_schedule", "load_photos", "fit_summary", "fit_and_write", "job_key",
           "is_complete", "JOB_FILE", "JOB_FORMAT", "sha256_file", "result_fields"]

JOB_FILE = "job.json"
JOB_FORMAT = "mitsuface-batch-job"
JOB_VERSION = 1


@dataclass(frozen=True)
class FitOptions:
    """The ``fit`` options that apply to every job of a batch (and to ``mitsuface fit``)."""

    model: str | None = None
    renderer: str = "pbr"
    schedule: str | None = None
    """A schedule TOML file; None: the default schedule ending at ``resolution``."""
    resolution: int = 256
    iterations_scale: float = 1.0
    seed: int = 0
    spp: int = 32
    variant: str = "auto"
    deterministic: bool = False
    allow_grey: bool = False
    detector: str = "auto"
    no_limits: bool = False

    @classmethod
    def from_args(cls, args) -> "FitOptions":
        """From a parsed ``fit``/``demo``/``fit-batch`` command line (missing flags keep their defaults)."""
        kw = {}
        for f in dataclasses.fields(cls):
            v = getattr(args, f.name, None)
            if v is not None:
                kw[f.name] = v
        return cls(**kw)

    def key(self, schedule) -> dict[str, Any]:
        """What changes a result: everything but the model path (its id stands for it) and the limits."""
        return _plain({"renderer": self.renderer, "schedule": schedule.to_dict(), "seed": int(self.seed),
                       "spp": int(self.spp), "variant": self.variant, "deterministic": bool(self.deterministic),
                       "allow_grey": bool(self.allow_grey), "detector": self.detector})


def _plain(d):
    """JSON-normal form (tuples -> lists), so a key read back from a file compares equal."""
    return json.loads(json.dumps(d))


@dataclass(frozen=True)
class Job:
    """One fit: the photos of one person (one multi-image fit), each with its landmark source."""

    name: str
    images: tuple[str, ...]
    landmarks: tuple[str, ...]
    """Per image: a ``.pts`` path or ``"auto"`` (detected)."""
    person: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "images", tuple(str(i) for i in self.images))
        object.__setattr__(self, "landmarks", tuple(str(i) for i in self.landmarks))
        if not self.images or len(self.images) != len(self.landmarks):
            raise ValueError(f"job {self.name!r}: one landmark source per image "
                             f"({len(self.images)} images, {len(self.landmarks)} landmark entries)")


def fit_schedule(options: FitOptions):
    """The schedule the options ask for, checked against the limits."""
    from ..fit.schedule import default_schedule, load_schedule
    from ..validate import check_schedule_limits

    schedule = load_schedule(options.schedule) if options.schedule else default_schedule(options.resolution)
    if options.iterations_scale != 1.0:
        schedule = schedule.scaled(options.iterations_scale)
    check_schedule_limits(schedule, options.schedule or "--resolution/--iterations-scale",
                          no_limits=options.no_limits)
    return schedule


def load_photos(images: Sequence, landmarks: Sequence[str], options: FitOptions) -> list:
    """Read every photo and its landmarks (``"auto"``: detected); raises InputFileError."""
    from ..fit.pipeline import load_photo

    return [load_photo(img, None if lm == "auto" else lm, allow_grey=options.allow_grey,
                       detector_name=options.detector) for img, lm in zip(images, landmarks)]


def fit_summary(model, pf, seconds: float) -> dict:
    """``summary.json`` of a fit: stages, energies, time, per-image landmark errors."""
    from ..fit.outputs import fitted_landmarks_px

    per_image = []
    for ph, p, lf in zip(pf.photos, pf.result.params, pf.landmark_fits):
        lm = fitted_landmarks_px(model, p)
        per_image.append({
            "image": ph.source, "grey": ph.grey,
            "landmark_error_px_mean": float(np.linalg.norm(lm - ph.landmarks, axis=1).mean()),
            "landmark_only_fit_rms_px": float(lf.rms_px),
        })
    last = pf.result.history[-1] if pf.result.history else None
    stages = [{"name": e.stage.name, "start_energy": e.start_energy, "best_energy": e.best_energy,
               "backtracks": e.backtracks} for e in pf.result.stages]
    return {"format": "mitsuface-fit-summary", "version": 1, "model_id": model.id,
            "schedule": pf.result.schedule.to_dict(), "stages": stages,
            "seconds": round(seconds, 2), "renderer": pf.result.renderer,
            "stage_seconds": {k: round(v, 2) for k, v in pf.result.stage_times_s.items()},
            "frozen_traces": int(getattr(pf.result, "traces", 0)),
            "final_energy": None if last is None else last.energy,
            "final_terms": None if last is None else last.terms, "images": per_image}


def fit_and_write(model, photos, images: Sequence, out, options: FitOptions, schedule, *,
                  callback: Callable | None = None,
                  extra_files: Mapping[str, Callable[[Path, dict], object]] | None = None) -> tuple[dict, dict]:
    """Fit ``photos`` (one person) and write the result folder ``out`` as a set.

    Args:
        images: the photos' files (their EXIF orientation is recorded in the summary).
        extra_files: name -> writer(path, summary) of more files written inside the same
            atomic step (a batch job's ``job.json``).
    Returns:
        (name -> path of every file written, the summary).
    """
    from ..fit.outputs import write_fit_outputs
    from ..fit.pipeline import fit_photos
    from ..io.image import exif_orientation

    t0 = time.perf_counter()
    pf = fit_photos(model, photos, renderer=options.renderer, schedule=schedule, seed=options.seed,
                    callback=callback)
    summary = fit_summary(model, pf, time.perf_counter() - t0)
    summary["deterministic"] = bool(options.deterministic)
    summary["seed"] = int(options.seed)
    for entry, img in zip(summary["images"], images):
        entry["exif_orientation"] = exif_orientation(img)  # applied on reading (1 = none)
    writers = {"summary.json": lambda path: path.write_text(json.dumps(summary, indent=1))}
    for name, w in (extra_files or {}).items():
        writers[name] = lambda path, w=w: w(path, summary)
    files = write_fit_outputs(model, pf, out, renderer=options.renderer, spp=options.spp, extra_files=writers)
    return files, summary


# ------------------------------------------------------------------ job keys and validity
def job_key(job: Job, model_id: str, options_key: dict) -> dict[str, Any]:
    """Model id, options and input checksums of a job (raises OSError for an unreadable input)."""
    inputs = [{"image_sha256": sha256_file(img), "landmarks": "auto" if lm == "auto" else sha256_file(lm)}
              for img, lm in zip(job.images, job.landmarks)]
    return _plain({"model_id": model_id, "options": options_key, "inputs": inputs})


def required_files(n_images: int) -> list[str]:
    """The files whose presence makes a job folder complete (besides ``job.json``)."""
    names = ["summary.json", "face.ply"]
    for i in range(n_images):
        sfx = "" if i == 0 else f"_{i}"
        names += [f"params{sfx}.json", f"report{sfx}.png", f"landmarks{sfx}.pts"]
    return names


def read_job_file(folder) -> dict | None:
    """The job folder's ``job.json``, or None if absent or unreadable."""
    try:
        d = json.loads((Path(folder) / JOB_FILE).read_text())
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) and d.get("format") == JOB_FORMAT else None


def is_complete(folder, key: dict) -> bool:
    """Whether ``folder`` holds a complete result of a job with this key."""
    folder = Path(folder)
    d = read_job_file(folder)
    if d is None or d.get("key") != key:
        return False
    n = len(key.get("inputs", []))
    if not all((folder / name).is_file() for name in required_files(n)):
        return False
    for i in range(n):
        try:
            p = json.loads((folder / f"params{'' if i == 0 else f'_{i}'}.json").read_text())
        except (OSError, ValueError):
            return False
        if not isinstance(p, dict) or p.get("model_id") != key["model_id"]:
            return False
    return True


def result_fields(summary: dict) -> dict[str, Any]:
    """The per-job figures of the results table, from a fit summary."""
    errs = [e["landmark_error_px_mean"] for e in summary.get("images", [])]
    return {"seconds": summary.get("seconds"), "final_energy": summary.get("final_energy"),
            "terms": summary.get("final_terms") or {},
            "landmark_error_px": float(np.mean(errs)) if errs else None,
            "landmark_error_px_per_image": errs, "model_id": summary.get("model_id")}


def job_document(job: Job, key: dict, summary: dict, worker: dict, attempt: int) -> dict:
    """The content of ``job.json``: the job, its key, its figures and where it ran."""
    return {"format": JOB_FORMAT, "version": JOB_VERSION, "job": job.name, "person": job.person,
            "images": list(job.images), "landmarks": list(job.landmarks), "key": key,
            "result": result_fields(summary), "worker": worker, "attempt": attempt,
            "written_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
