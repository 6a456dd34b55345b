"""A model bootstrapped from raw scans (Blanz & Vetter 1999, §3): register, build, refit, rebuild.

:func:`bootstrap_model` registers every scan to a reference model
(:func:`mitsuface.scans.register.register_scan`), builds a PCA model from the registered
scans (:func:`mitsuface.model.build.build_model`), and for each further round refits and
refines every scan with the new model and rebuilds it.  :func:`build_model_from_scans` does
the same for a folder of scans with their landmark files (``mitsuface build-model --register``).
"""
from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..io.errors import InputFileError
from ..io.scan import SCAN_SUFFIXES, check_landmarks_on_scan, load_scan, load_scan_landmarks
from ..model.build import Exemplars, build_model
from ..model.morphable import MorphableModel
from .register import Registration, RegistrationSettings, register_scan

__all__ = ["bootstrap_model", "build_model_from_scans", "scan_files", "landmark_file", "MIN_SCANS"]


MIN_SCANS = 3
"""Registered scans a bootstrapped model needs at the least."""


def landmark_file(scan: Path) -> Path | None:
    """The 3D landmark file beside a scan (``SCAN.ljson``, ``SCAN.txt`` ...), or None."""
    for suffix in (".ljson", ".lm3.txt", ".txt", ".landmarks.txt"):
        for cand in (scan.with_suffix(suffix), scan.parent / (scan.stem + suffix)):
            if cand.is_file():
                return cand
    return None


def scan_files(folder) -> list[Path]:
    """The scans (``.obj/.ply/.glb``) of a folder, sorted by name."""
    return sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in SCAN_SUFFIXES and not p.name.startswith("."))


def build_model_from_scans(folder, reference: MorphableModel, *, rounds: int = 1, n_components: int | None = None,
                           variance_fraction: float | None = None, method: str = "nicp",
                           progress: Callable[[str, float], None] | None = None,
                           metadata: dict | None = None) -> tuple[MorphableModel, list[str]]:
    """Register every scan in a folder to ``reference`` and bootstrap a model (paper §3).

    Each scan (``.obj/.ply/.glb``) needs its 3D landmarks beside it (``SCAN.ljson`` or
    ``SCAN.txt``, see :mod:`mitsuface.io.scan`).  A scan that cannot be read or registered
    is reported and skipped.  Then :func:`bootstrap_model`
    runs ``rounds`` rounds of build, refit, refine, rebuild.

    Returns:
        (the model, report lines: one per scan, then the rounds).
    Raises:
        InputFileError: no scans in the folder; ValueError: fewer than 3 scans usable.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputFileError(folder, "a folder of scans with their landmark files", "no such folder")
    files = scan_files(folder)
    if not files:
        raise InputFileError(folder, f"scans ({', '.join(SCAN_SUFFIXES)}) with landmark files", "none")
    report_lines = []
    scans, lms, names = [], [], []
    for i, f in enumerate(files):
        lf = landmark_file(f)
        try:
            if lf is None:
                raise InputFileError(f, f"a landmark file {f.stem}.ljson or {f.stem}.txt beside it", "none")
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                sc = load_scan(f)
                L = load_scan_landmarks(lf)
                check_landmarks_on_scan(L, sc, lf)
            scans.append(sc)
            lms.append(L)
            names.append(f.stem)
            notes = "; ".join(str(w.message) for w in caught)
            report_lines.append(f"{f.name}: read" + (f" ({notes})" if notes else ""))
        except (InputFileError, ValueError) as e:
            report_lines.append(f"{f.name}: skipped: {e}")
        if progress:
            progress("reading", (i + 1) / len(files))
    settings = RegistrationSettings(method=method, texture_size=0)
    model, results = bootstrap_model(reference, scans, lms, rounds=rounds, n_components=n_components,
                                     variance_fraction=variance_fraction, settings=settings, progress=progress)
    for name, r in zip(names, results):
        if isinstance(r, Registration):
            d = r.metrics["registered"]["scan_to_reg"]
            report_lines.append(f"{name}: registered, scan->registered median {d['median']:.3f} mm, "
                                f"p90 {d['p90']:.3f} mm")
        else:
            report_lines.append(f"{name}: registration failed, skipped: {r}")
    meta = dict(model.metadata)
    meta.update(metadata or {})
    meta["exemplars"] = [n for n, r in zip(names, results) if isinstance(r, Registration)]
    meta["provenance"] = (f"{model.metadata.get('provenance', '')}; registered to {reference.id} with {method}, "
                          f"{rounds} bootstrapping rounds, from {folder}")
    used = [f for f, n in zip(files, names) if n in meta["exemplars"]]
    meta["licence"] = _licences(reference, used)
    return dataclasses.replace(model, metadata=meta), report_lines


LICENCE_PATTERNS = ("LICENSE*", "LICENCE*", "COPYING*", "*.LICENSE*")
"""Files beside a scan that hold its licence."""


def scan_licence(scan: Path) -> str:
    """The licence of a scan: the first line of each licence file beside it (its folder),
    or a note that none was found."""
    texts = []
    for pattern in LICENCE_PATTERNS:
        for f in sorted(scan.parent.glob(pattern)):
            if f.is_file():
                first = next((ln.strip() for ln in f.read_text(errors="replace").splitlines() if ln.strip()), "")
                texts.append(f"{f.name}: {first[:200]}")
    return "; ".join(dict.fromkeys(texts)) or "no licence file found beside the scan"


def _licences(reference: MorphableModel, scans: list[Path]) -> str:
    """The bootstrapped model's licence: the reference model's and every registered scan's."""
    parts = [f"reference model {reference.metadata.get('name', reference.id)}: "
             f"{reference.metadata.get('licence', 'unknown')}"]
    parts += [f"scan {f.name}: {scan_licence(f)}" for f in scans]
    return " | ".join(parts)


def _colour_exemplars(good, reference: MorphableModel):
    """(m, n, 3) colours; where a scan had no data, the mean of the scans that had (else the
    reference's mean colour), so the colour PCA sees no holes."""
    C = np.stack([x.colors for x in good]).astype(np.float64)
    M = np.stack([x.color_valid for x in good])
    cnt = M.sum(axis=0)
    mean = np.where(cnt[:, None] > 0, (C * M[..., None]).sum(axis=0) / np.maximum(cnt, 1)[:, None],
                    reference.color.mean.reshape(-1, 3))
    return np.where(M[..., None], C, mean[None]).astype(np.float32)


def bootstrap_model(reference: MorphableModel, scans: Sequence, landmarks: Sequence, *, rounds: int = 1,
                    n_components: int | None = None, variance_fraction: float | None = None,
                    settings: RegistrationSettings = RegistrationSettings(), use_landmarks=None,
                    progress: Callable[[str, float], None] | None = None):
    """The paper's bootstrapping: register every scan, build a model, refit, refine, rebuild.

    Args:
        reference: the starting model (its mean is the reference face; its components,
            if any, guide the first model fit).  It supplies the topology, landmarks, UVs,
            expressions and face region of every model built.
        scans, landmarks: the scans and their (68, 3) landmarks.
        rounds: how many build-and-register-again rounds follow the first registration
            (0: register once and build).
        n_components / variance_fraction: components of each built model (default: all).
    Returns:
        (the final model, list with a :class:`Registration` or the exception per scan, of
        the last round).  A scan that fails is skipped, not fatal.
    """
    model = reference
    results: list = []
    for r in range(rounds + 1):
        results = []
        for i, (sc, lm) in enumerate(zip(scans, landmarks)):
            try:
                results.append(register_scan(model, sc, lm, settings=settings, use_landmarks=use_landmarks))
            except (ValueError, np.linalg.LinAlgError) as e:
                results.append(e)
            if progress:
                progress(f"round {r}: registering", (i + 1) / len(scans))
        good = [x for x in results if isinstance(x, Registration)]
        if len(good) < MIN_SCANS:
            raise ValueError(f"only {len(good)} of {len(scans)} scans registered; a model needs at least {MIN_SCANS}")
        V = np.stack([x.vertices for x in good])
        has_colour = all(np.any(x.color_valid) for x in good)
        C = _colour_exemplars(good, reference) if has_colour else None
        ex = Exemplars.from_arrays(V, reference.triangles, C)
        k = None if n_components is None else min(n_components, len(good) - 1)
        built = build_model(ex, n_components=k, variance_fraction=variance_fraction,
                            metadata={"provenance": f"bootstrapped from {len(good)} registered scans "
                                                    f"({r + 1} registration rounds)"})
        meta = {k2: v for k2, v in reference.metadata.items() if k2 not in ("id", "attributes", "attribute_check")}
        meta.update({"name": "bootstrapped", "provenance": built.metadata["provenance"],
                     "color_model": built.metadata["color_model"] if C is not None else
                     reference.metadata.get("color_model", ""), "exemplars": list(built.metadata["exemplars"])})
        model = dataclasses.replace(reference, shape=built.shape, color=built.color if C is not None else reference.color,
                                    attributes=(), metadata=meta)
    return model, results
