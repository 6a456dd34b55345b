"""Reusable argument and input checks: limits, numbers, files, output locations, extras.

Each check raises :class:`ArgumentError` (an argument) or
:class:`~mitsuface.io.errors.InputFileError` (a file) whose message names the argument or
file, what was expected and what was found; the CLI turns them into one line and exit
status 2.  :mod:`mitsuface.validate` applies them to a parsed command line before any work
starts; the batch worker applies :func:`check_fit_inputs` to each job.

Limits against unbounded work (:data:`LIMITS`: faces, views, samples per pixel,
resolutions, iterations) are *soft*: ``--no-limits`` lifts them.  Hard bounds (a count of
at least 1, a seed that fits the samplers, finite numbers) always hold.
"""
from __future__ import annotations

import importlib.util
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

from .io.atomic import is_replaceable_result
from .io.errors import InputFileError
from .io.formats import sniff_model_kind
from .io.hashing import sha256_file
from .landmarks.detect import INSTALL_HINT as DETECT_INSTALL_HINT
from .params import RenderParameters

__all__ = ["ArgumentError", "MissingExtraError", "Limits", "LIMITS", "SEED_LIMIT", "check_int", "check_float",
           "check_input_file", "check_output_folder", "check_output_file", "require_extra", "check_model_arg",
           "require_detector", "load_params", "check_fit_inputs", "check_schedule_limits", "FIT_OUTPUT_BYTES",
           "FACE_FILE_BYTES", "MIN_RENDER_SIDE_PX", "MIN_FIT_RESOLUTION_PX"]


class ArgumentError(ValueError):
    """A command-line argument out of range or of the wrong kind."""

    def __init__(self, argument: str, expected: str, found: str) -> None:
        self.argument, self.expected, self.found = argument, expected, found
        super().__init__(f"{argument}: expected {expected}, found {found}")


class MissingExtraError(ArgumentError):
    """An optional extra that a command needs is not installed."""

    def __init__(self, argument: str, what: str, missing: Sequence[str], hint: str) -> None:
        ValueError.__init__(self, f"{argument}: {what} needs {', '.join(missing)}, which "
                                  f"{'is' if len(missing) == 1 else 'are'} not installed: {hint}")
        self.argument, self.expected, self.found = argument, what, ", ".join(missing)


@dataclass(frozen=True)
class Limits:
    """Soft limits against unbounded work; ``--no-limits`` lifts them.

    Attributes:
        faces: faces written by one command (``sample -n``, ``morph --steps``, caricature factors).
        views: ``render --turntable`` views.
        spp: samples per pixel of any render.
        render_side_px: ``render --width/--height``.
        fit_resolution_px: ``fit --resolution`` and a schedule stage's ``resolution``.
        fit_iterations: iterations of a whole schedule after ``--iterations-scale``.
        iterations_scale: ``--iterations-scale``.
        fit_images: photos in one ``fit``.
        refine_steps: ``texture --refine`` steps.
        magnitude: coefficient scales, distances, caricature factors and attribute strengths.
        workers: ``fit-batch --workers``.
        rounds: ``build-model --register --rounds`` (bootstrapping rounds).
    """

    faces: int = 10_000
    views: int = 360
    spp: int = 4096
    render_side_px: int = 8192
    fit_resolution_px: int = 2048
    fit_iterations: int = 100_000
    iterations_scale: float = 20.0
    fit_images: int = 32
    refine_steps: int = 1000
    magnitude: float = 20.0
    workers: int = 256
    rounds: int = 20


LIMITS = Limits()


SEED_LIMIT = 2 ** 31
"""Seeds are 0 <= seed < 2**31 (they are mixed into 32-bit sampler seeds)."""


MIN_RENDER_SIDE_PX = 8


MIN_FIT_RESOLUTION_PX = 32


FACE_FILE_BYTES = 600_000
"""Room one face needs on disk (PLY ~370 kB + JSON; OBJ/GLB are larger), a generous estimate."""


FIT_OUTPUT_BYTES = 40_000_000
"""Room a one-photo fit's output folder needs, a generous estimate (measured: 17 MB with the textures)."""


SYSTEM_ROOTS = ("/proc", "/sys", "/dev")


MODEL_EXTRAS = {"bfm2009": ("bfm", ("scipy",)), "bfm-h5": ("bfm", ("h5py",))}
"""Model kinds whose readers need an optional extra: kind -> (extra, modules)."""


DETECTOR_PACKAGES = {"mediapipe": ("mediapipe",), "dlib": ("dlib", "face_recognition_models")}
"""Packages of each landmark detector; ``--landmarks auto`` needs the chosen one's (``--detector
auto``: any one complete set)."""


_SOFT = " (a limit against runaway work; --no-limits lifts it)"


def check_int(arg: str, value, lo: int | None = None, hi: int | None = None, *,
              soft_max: int | None = None, no_limits: bool = False) -> int | None:
    """An integer argument: ``lo <= value <= hi`` always, ``<= soft_max`` unless ``no_limits``."""
    if value is None:
        return None
    v = int(value)
    if lo is not None and v < lo:
        raise ArgumentError(arg, f"an integer >= {lo}", str(v))
    if hi is not None and v > hi:
        raise ArgumentError(arg, f"an integer <= {hi}", str(v))
    if soft_max is not None and not no_limits and v > soft_max:
        raise ArgumentError(arg, f"at most {soft_max}{_SOFT}", str(v))
    return v


def check_float(arg: str, value, lo: float | None = None, hi: float | None = None, *,
                lo_open: bool = False, soft_abs_max: float | None = None, no_limits: bool = False) -> float | None:
    """A finite number: ``lo <= value`` (``<`` with ``lo_open``), ``<= hi``, ``|value| <= soft_abs_max``."""
    if value is None:
        return None
    v = float(value)
    if not math.isfinite(v):
        raise ArgumentError(arg, "a finite number", str(value))
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise ArgumentError(arg, f"a number {'>' if lo_open else '>='} {lo:g}", f"{v:g}")
    if hi is not None and v > hi:
        raise ArgumentError(arg, f"a number <= {hi:g}", f"{v:g}")
    if soft_abs_max is not None and not no_limits and abs(v) > soft_abs_max:
        raise ArgumentError(arg, f"a magnitude of at most {soft_abs_max:g}{_SOFT}",
                            f"{v:g}")
    return v


def check_input_file(arg: str, path, what: str) -> Path:
    """An input that must be an existing, readable regular file."""
    p = Path(path)
    if not p.exists():
        raise InputFileError(p, what, f"no such file (given as {arg})")
    if p.is_dir():
        raise InputFileError(p, what, f"a folder (given as {arg})")
    if not p.is_file():
        raise InputFileError(p, what, f"not a regular file (given as {arg})")
    try:
        with open(p, "rb") as f:
            f.read(1)
    except OSError as e:
        raise InputFileError(p, what, f"an unreadable file ({e.strerror})") from None
    return p


def _under_system_root(p: Path) -> str | None:
    for q in (Path(os.path.abspath(p)), p.resolve()):
        for root in SYSTEM_ROOTS:
            if q == Path(root) or Path(root) in q.parents:
                return root
    return None


def _nearest_existing(p: Path) -> Path:
    q = Path(os.path.abspath(p))
    while not q.exists() and q != q.parent:
        q = q.parent
    return q


def _check_writable_folder(arg: str, folder: Path, need_bytes: int, shown: Path) -> None:
    """``folder`` (existing) can take new files: writable, not read-only, with room."""
    if not folder.is_dir():
        raise ArgumentError(arg, "a path whose parent folders are folders", f"{folder} is a file ({shown})")
    try:
        st = os.statvfs(folder)
    except OSError as e:
        raise ArgumentError(arg, "a location that can be written", f"{folder}: {e.strerror}") from None
    if st.f_flag & getattr(os, "ST_RDONLY", 1):
        raise ArgumentError(arg, "a location on a writable file system", f"{folder} is on a read-only file system")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ArgumentError(arg, "a location you may write to", f"no write permission in {folder}")
    free = st.f_bavail * st.f_frsize
    if need_bytes and free < need_bytes:
        raise ArgumentError(arg, f"at least {need_bytes / 1e6:.0f} MB free for the outputs",
                            f"{free / 1e6:.1f} MB free on the file system of {folder}")


def _check_location(arg: str, path, need_bytes: int) -> Path:
    p = Path(path)
    if not str(path).strip():
        raise ArgumentError(arg, "a path", "an empty string")
    root = _under_system_root(p)
    if root is not None:
        raise ArgumentError(arg, "a location on an ordinary file system", f"{p} (under {root})")
    anc = _nearest_existing(p)
    if anc != Path(os.path.abspath(p)) and not anc.is_dir():
        raise ArgumentError(arg, "a path whose parent folders are folders", f"{anc} is a file")
    return anc


def check_output_folder(arg: str, path, *, need_bytes: int = 0, replaced_as_set: bool = False) -> Path:
    """An output folder: absent (it will be made), or a folder that can take the outputs.

    ``replaced_as_set``: the folder will be replaced as a whole (a fit's results), so it must
    be new, empty, or an earlier result (holding ``params.json``), never a folder of other files.
    """
    p = Path(path)
    anc = _check_location(arg, p, need_bytes)
    if p.exists() and not p.is_dir():
        raise ArgumentError(arg, "a folder for the outputs", f"{p} is an existing file")
    if p.is_dir():
        _check_writable_folder(arg, p, need_bytes, p)
        if replaced_as_set:
            _check_writable_folder(arg, Path(os.path.abspath(p)).parent, 0, p)
            if not is_replaceable_result(p):
                entries = sorted(e.name for e in p.iterdir())
                shown = ", ".join(entries[:4]) + (", ..." if len(entries) > 4 else "")
                raise ArgumentError(arg, "a new folder, an empty one, or an earlier mitsuface result folder, "
                                         "which is replaced as a whole",
                                    f"{p} holding other files ({shown})")
            if Path(os.path.abspath(p)) == Path.cwd() or Path(os.path.abspath(p)) in Path.cwd().parents:
                raise ArgumentError(arg, "a result folder that is not the current folder or above it", str(p))
    else:
        _check_writable_folder(arg, anc, need_bytes, p)
    return p


def check_output_file(arg: str, path, suffixes: Iterable[str], *, need_bytes: int = 0) -> Path:
    """An output file with one of ``suffixes`` whose folder can be written."""
    p = Path(path)
    sfx = tuple(suffixes)
    anc = _check_location(arg, p, need_bytes)
    if p.suffix.lower() not in sfx:
        raise ArgumentError(arg, f"a file name ending in {' or '.join(sfx)}",
                            f"{p.name!r}" + (" (a folder)" if p.is_dir() else ""))
    if p.is_dir():
        raise ArgumentError(arg, "a file name", f"{p} is an existing folder")
    if p.exists() and not p.is_file():
        raise ArgumentError(arg, "a regular file", f"{p} is a special file")
    parent = Path(os.path.abspath(p)).parent
    _check_writable_folder(arg, parent if parent.exists() else anc, need_bytes, p)
    return p


def require_extra(arg: str, what: str, extra: str, modules: Sequence[str]) -> None:
    """Stop before work starts when an optional extra's modules are missing."""
    missing = [m for m in modules if _missing(m)]
    if missing:
        raise MissingExtraError(arg, what, missing, f"pip install 'mitsuface[{extra}]'")


def _missing(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is None
    except (ImportError, ValueError):
        return True


def check_model_arg(arg: str, path) -> None:
    """A ``--model`` (or model input): a readable model file whose reader is installed."""
    if path in (None, "default"):
        return
    p = check_input_file(arg, path, "a morphable model file (.npz, BFM .mat/.h5, eos .bin)")
    kind = sniff_model_kind(p)
    if kind in MODEL_EXTRAS:
        extra, modules = MODEL_EXTRAS[kind]
        with open(p, "rb") as f:
            head = f.read(600)
        if kind == "bfm2009" and (head.startswith(b"MATLAB 7.3") or b"\x89HDF" in head):
            modules = ("h5py",)
        require_extra(arg, f"reading the Basel Face Model file {p.name}", extra, modules)


def require_detector(arg: str, detector: str = "auto") -> None:
    """Stop before work starts when no landmark detector (or not the chosen one) is installed."""
    chosen = DETECTOR_PACKAGES if detector == "auto" else {detector: DETECTOR_PACKAGES.get(detector, ())}
    if any(all(not _missing(m) for m in pkgs) for pkgs in chosen.values()):
        return
    names = " or ".join("+".join(pkgs) for pkgs in chosen.values())
    what = "automatic landmarks (--landmarks auto" + ("" if detector == "auto" else f" --detector {detector}") + ")"
    raise MissingExtraError(arg, what, [names], DETECT_INSTALL_HINT)


def _null_fields(d: Any, prefix: str = "") -> list[str]:
    out = []
    if isinstance(d, dict):
        for k, v in d.items():
            name = f"{prefix}.{k}" if prefix else str(k)
            if v is None:
                out.append(name)
            else:
                out += _null_fields(v, name)
    elif isinstance(d, list):
        for i, v in enumerate(d):
            if v is None:
                out.append(f"{prefix}[{i}]")
            elif isinstance(v, (dict, list)):
                out += _null_fields(v, f"{prefix}[{i}]")
    return out


def _nullable_fields() -> set[str]:
    """Parameter-JSON fields where ``null`` means "the default" (null in a default file)."""
    return {"camera.principal_point_px", *_null_fields(RenderParameters().to_dict())}


def load_params(path, model=None, arg: str = "face"):
    """Read a render-parameter / coefficient JSON, naming the file and field for every fault.

    Checks ``null`` fields, wrong types, and coefficient counts against ``model``.
    Returns:
        :class:`~mitsuface.params.RenderParameters`.
    """
    p = check_input_file(arg, path, "a render-parameter JSON file")
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise InputFileError(p, "JSON text", "binary data") from None
    except json.JSONDecodeError as e:
        raise InputFileError(p, "JSON text", f"invalid JSON ({e})") from None
    if not isinstance(d, dict):
        raise InputFileError(p, "a JSON object", type(d).__name__)
    nullable = _nullable_fields()
    nulls = [n for n in _null_fields(d) if n not in nullable]
    if nulls:
        raise InputFileError(p, "a value in every field", f"null in {', '.join(nulls[:5])}"
                             + (f" and {len(nulls) - 5} more" if len(nulls) > 5 else ""))
    for section in ("coefficients", "pose", "camera", "illumination", "material", "color_transform"):
        if section in d and not isinstance(d[section], dict):
            raise InputFileError(p, f"{section!r}: a JSON object", f"{type(d[section]).__name__}")
    try:
        params = RenderParameters.from_dict(d, str(p))
    except InputFileError:
        raise
    except (TypeError, ValueError, AttributeError, KeyError) as e:
        raise InputFileError(p, "render parameters with numbers where numbers belong",
                             f"{type(e).__name__}: {e}") from None
    if model is not None:
        if params.model_id and params.model_id != model.id:
            raise InputFileError(p, f"coefficients of model {model.id}", f"coefficients of model {params.model_id}")
        c = params.coefficients
        for name, arr, k in (("shape", c.shape, model.shape.n_components),
                             ("color", c.color, model.color.n_components),
                             ("expression", c.expression, model.n_expressions)):
            n = int(arr.shape[-1]) if getattr(arr, "ndim", 0) else 0
            if n > k:
                raise InputFileError(p, f"at most {k} {name} coefficients (the model {model.id} has {k})",
                                     f"{n} in 'coefficients.{name}'")
    return params


def check_fit_inputs(images: Sequence, landmarks: Sequence | None, *, no_limits: bool = False,
                     detector: str = "auto") -> list[str]:
    """Photos and ``--landmarks`` of one fit: counts, files, and no .pts reused for different photos.

    Returns:
        The landmark source per image (a .pts path or "auto").
    """
    check_int("images", len(images), 1, soft_max=LIMITS.fit_images, no_limits=no_limits)
    for img in images:
        check_input_file("images", img, "an image file (PNG, JPEG or EXR)")
    lms = list(landmarks) if landmarks else ["auto"]
    if len(lms) not in (1, len(images)):
        raise ArgumentError("--landmarks", f"one entry, or one per image ({len(images)})",
                            f"{len(lms)} entries for {len(images)} images")
    for lm in lms:
        if lm != "auto":
            check_input_file("--landmarks", lm, "an iBUG .pts landmark file")
    if "auto" in lms:
        require_detector("--landmarks", detector)
    if len(lms) == 1:
        lms = lms * len(images)
    # one landmark file (or identical contents) for two different photos: a silent wrong fit
    img_digest = [sha256_file(i) for i in images]
    by_pts: dict[str, tuple[int, str]] = {}
    for i, lm in enumerate(lms):
        if lm == "auto":
            continue
        key = sha256_file(lm)
        if key in by_pts:
            j, first = by_pts[key]
            if img_digest[i] != img_digest[j]:
                same = "the same file" if Path(first).resolve() == Path(lm).resolve() else "identical files"
                raise ArgumentError("--landmarks", "one .pts file per photo, each made for its photo",
                                    f"{same} {first}{'' if same == 'the same file' else ' and ' + str(lm)} "
                                    f"for the different photos {images[j]} and {images[i]}")
        else:
            by_pts[key] = (i, str(lm))
    return [str(x) for x in lms]


def check_schedule_limits(schedule, source: str, *, no_limits: bool = False) -> None:
    """A schedule's resolutions, samples and total iterations within :data:`LIMITS`."""
    if no_limits:
        return
    for i, st in enumerate(schedule.stages):
        if st.resolution > LIMITS.fit_resolution_px:
            raise InputFileError(source, f"stage {i + 1} ({st.name}): resolution <= {LIMITS.fit_resolution_px} px"
                                         f"{_SOFT}", f"resolution = {st.resolution}")
        for key in ("spp", "spp_grad"):
            v = getattr(st, key)
            if v is not None and v > LIMITS.spp:
                raise InputFileError(source, f"stage {i + 1} ({st.name}): {key} <= {LIMITS.spp}{_SOFT}",
                                     f"{key} = {v}")
    total = schedule.total_iterations
    if total > LIMITS.fit_iterations:
        raise InputFileError(source, f"at most {LIMITS.fit_iterations} iterations in all{_SOFT}",
                             f"{total}")
