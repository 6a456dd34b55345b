"""Batch jobs, their keys, and when a job's result is still valid.

A job runs :func:`mitsuface.results.run.fit_and_write` (as ``mitsuface fit`` does) and writes ``job.json`` inside the
same atomic step as the other outputs (:func:`mitsuface.io.atomic.atomic_folder`), so a
job folder either holds a complete result with its ``job.json`` or does not exist.  A
rerun skips a job when :func:`is_complete` finds its folder complete and its key -- model
id, fit options (the schedule in full) and the SHA-256 of every input file -- unchanged.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..io.hashing import sha256_file
from ..results import folder as fit_folder
from ..results.run import json_normal

__all__ = ["Job", "job_key", "is_complete", "read_job_file", "job_document", "result_fields", "JOB_FILE",
           "JOB_FORMAT"]

JOB_FILE = "job.json"
JOB_FORMAT = "mitsuface-batch-job"
JOB_VERSION = 1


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

    def absolute(self) -> "Job":
        """The same job with every path absolute (from this process's working folder): what a
        worker in another folder or on another machine needs."""
        return dataclasses.replace(self, images=tuple(os.path.abspath(i) for i in self.images),
                                   landmarks=tuple(lm if lm == "auto" else os.path.abspath(lm)
                                                   for lm in self.landmarks))


# ------------------------------------------------------------------ job keys and validity
def job_key(job: Job, model_id: str, options_key: dict) -> dict[str, Any]:
    """Model id, options and input checksums of a job (raises OSError for an unreadable input)."""
    inputs = [{"image_sha256": sha256_file(img), "landmarks": "auto" if lm == "auto" else sha256_file(lm)}
              for img, lm in zip(job.images, job.landmarks)]
    return json_normal({"model_id": model_id, "options": options_key, "inputs": inputs})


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
    return fit_folder.is_complete(folder, len(key.get("inputs", [])), key["model_id"])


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
