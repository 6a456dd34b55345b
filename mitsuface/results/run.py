"""One fit into its folder: the fit options, the schedule they ask for, the photos, and
:func:`fit_and_write`, the one place that fits photos and writes the result folder
(``mitsuface fit`` and every batch job run it)."""
from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..checks import ArgumentError, check_schedule_limits
from ..fit.schedule import default_schedule, load_schedule
from ..io.image import exif_orientation
from .folder import SUMMARY_FILE, fit_summary

__all__ = ["FitOptions", "fit_schedule", "load_photos", "fit_and_write", "json_normal"]


@dataclass(frozen=True)
class FitOptions:
    """The ``fit`` options that apply to every job of a batch (and to ``mitsuface fit``)."""

    model: str | None = None
    renderer: str = "pbr"
    schedule: str | None = None
    """A schedule TOML file; None: the default schedule ending at ``resolution``."""
    resolution: int = 256
    schedule_set: tuple[str, ...] = ()
    """``STAGE.KEY=VALUE`` edits of the schedule (:meth:`Schedule.with_overrides`), in order."""
    iterations_scale: float = 1.0
    seed: int = 0
    spp: int = 32
    variant: str = "auto"
    deterministic: bool = False
    allow_grey: bool = False
    detector: str = "auto"
    no_limits: bool = False
    force: bool = False
    """Fit landmarks that the detector places on no face of the photo."""

    @classmethod
    def from_args(cls, args) -> "FitOptions":
        """From a parsed ``fit``/``demo``/``fit-batch`` command line (missing flags keep their defaults)."""
        kw = {}
        for f in dataclasses.fields(cls):
            v = getattr(args, f.name, None)
            if isinstance(v, list):
                v = tuple(v)
            if v is not None:
                kw[f.name] = v
        return cls(**kw)

    def absolute(self) -> "FitOptions":
        """The same options with the model and schedule files as absolute paths (from this
        process's working folder), as a batch hands them to its workers."""
        model = self.model if self.model in (None, "default") else os.path.abspath(self.model)
        schedule = os.path.abspath(self.schedule) if self.schedule else self.schedule
        return dataclasses.replace(self, model=model, schedule=schedule)

    def key(self, schedule) -> dict[str, Any]:
        """What changes a result: everything but the model path (its id stands for it) and the limits."""
        return json_normal({"renderer": self.renderer, "schedule": schedule.to_dict(), "seed": int(self.seed),
                       "spp": int(self.spp), "variant": self.variant, "deterministic": bool(self.deterministic),
                       "allow_grey": bool(self.allow_grey), "detector": self.detector})


def json_normal(d):
    """JSON-normal form (tuples -> lists), so a key read back from a file compares equal."""
    return json.loads(json.dumps(d))


def fit_schedule(options: FitOptions):
    """The schedule the options ask for, checked against the limits."""
    schedule = load_schedule(options.schedule) if options.schedule else default_schedule(options.resolution)
    if options.schedule_set:
        try:
            schedule = schedule.with_overrides(options.schedule_set)
        except ValueError as e:
            raise ArgumentError("--set", "STAGE.KEY=VALUE edits of the schedule", str(e)) from None
    if options.iterations_scale != 1.0:
        schedule = schedule.scaled(options.iterations_scale)
    check_schedule_limits(schedule, options.schedule or "--resolution/--iterations-scale",
                          no_limits=options.no_limits)
    return schedule


def load_photos(images: Sequence, landmarks: Sequence[str], options: FitOptions) -> list:
    """Read every photo and its landmarks (``"auto"``: detected); raises InputFileError."""
    from ..fit.photos import load_photo

    return [load_photo(img, None if lm == "auto" else lm, allow_grey=options.allow_grey,
                       detector_name=options.detector, force=options.force) for img, lm in zip(images, landmarks)]


def fit_and_write(model, photos, images: Sequence, out, options: FitOptions, schedule, *,
                  callback: Callable | None = None, on_phase: Callable[[str, float], None] | None = None,
                  extra_files: Mapping[str, Callable[[Path, dict], object]] | None = None,
                  startup_s: float | None = None) -> tuple[dict, dict]:
    """Fit ``photos`` (one person) and write the result folder ``out`` as a set.

    Args:
        images: the photos' files (their EXIF orientation is recorded in the summary).
        callback: receives every iteration's :class:`~mitsuface.fit.loop.FitEvent`.
        on_phase: ``on_phase(name, seconds)`` after the fit and after each phase of writing
            its outputs (the times also go into ``summary.json``'s ``phase_seconds``).
        extra_files: name -> writer(path, summary) of more files written inside the same
            atomic step (a batch job's ``job.json``).
        startup_s: the caller's time before the fit (the command's start-up: imports, reading
            the photos and checking their landmarks, the model, the Mitsuba variant), reported
            first as the phase ``start-up``.
    Returns:
        (name -> path of every file written, the summary).
    """
    from ..fit.photos import fit_photos  # (Dr.Jit: not imported by a batch's coordinator)
    from .write import shape_std_mm, write_fit_folder

    phases: dict[str, float] = {}

    def phase(name: str, seconds: float) -> None:
        phases[name] = round(phases.get(name, 0.0) + seconds, 2)
        if on_phase is not None:
            on_phase(name, seconds)

    if startup_s is not None:
        phase("start-up", startup_s)

    t0 = time.perf_counter()
    pf = fit_photos(model, photos, renderer=options.renderer, schedule=schedule, seed=options.seed,
                    callback=callback)
    seconds = time.perf_counter() - t0
    phase("fit", seconds)
    summary = fit_summary(model, pf, seconds)
    std = shape_std_mm(model, pf)
    summary.update(deterministic=bool(options.deterministic), seed=int(options.seed), output_spp=int(options.spp),
                   phase_seconds=phases, shape_std_mm={"median": round(float(np.median(std)), 3),
                                                       "p90": round(float(np.percentile(std, 90)), 3)})
    for entry, img in zip(summary["images"], images):
        entry["exif_orientation"] = exif_orientation(img)  # applied on reading (1 = none)
    writers = {SUMMARY_FILE: lambda path: path.write_text(json.dumps(summary, indent=1))}
    for name, w in (extra_files or {}).items():
        writers[name] = lambda path, w=w: w(path, summary)
    files = write_fit_folder(model, pf, out, renderer=options.renderer, spp=options.spp, extra_files=writers,
                             on_phase=phase, std_mm=std)
    return files, summary
