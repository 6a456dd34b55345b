"""One validation layer for the command line: every argument and input checked before work starts.

:func:`validate` looks at a parsed command line (``argparse.Namespace``) and checks each
argument it knows by name, whatever the command (the checks themselves are
:mod:`mitsuface.checks`): numbers in range, input files present and readable, output
locations writable and of the right kind (a folder, or a file with a known suffix; not
under ``/proc``, ``/sys`` or ``/dev``; on a writable file system with room), counts that
depend on the inputs (scans per model), and the optional extras a command will need.  An
output never replaces an input: an ``--out`` that is, or (for a folder replaced as a set)
holds, one of the command's inputs is refused, and so is a file the command would write
over one of its inputs.  A failure raises :class:`~mitsuface.checks.ArgumentError` (an
argument) or :class:`~mitsuface.io.errors.InputFileError` (a file), whose message names the
argument or file, what was expected and what was found; the CLI turns them into one line
and exit status 2.

New commands get these checks by using the same argument names (``--out``, ``--seed``,
``--spp``, ``--width`` ...); :data:`OUTPUT_KINDS` says what ``--out`` is for each command.
"""
from __future__ import annotations

import os
from pathlib import Path

from .checks import (FACE_FILE_BYTES, FIT_OUTPUT_BYTES, LIMITS, MIN_FIT_RESOLUTION_PX, MIN_RENDER_SIDE_PX,
                     SEED_LIMIT, ArgumentError, check_fit_inputs, check_float, check_input_file, check_int,
                     check_model_arg, check_output_file, check_output_folder, require_extra)
from .data import scene_path, shipped_scenes
from .io.errors import InputFileError
from .io.exemplars import EXEMPLAR_SUFFIXES
from .results.folder import check_fit_folder
from .results.relight import IMAGE_SUFFIXES
from .scans.bootstrap import MIN_SCANS, landmark_file, scan_files

__all__ = ["validate", "OUTPUT_KINDS", "output_files", "face_names", "sheet_name"]

OUTPUT_KINDS = {
    "sample": "folder", "morph": "folder", "caricature": "folder", "edit": "folder", "register": "folder",
    "fit": "result-folder", "demo": "result-folder", "fit-batch": "batch-folder",
    "relight": "result-folder-or-image", "build-model": "model-file", "render": "render",
}
"""What ``--out`` is per command: a folder files are added to, a result folder replaced as
a set (``fit``; ``relight`` also takes one image file), a batch's folder of job folders, a
model file, or a render (an image file, or a folder with --turntable)."""

INT_ARGS = (  # attribute, flag, lowest, highest, soft limit (a field of LIMITS)
    ("seed", "--seed", 0, SEED_LIMIT - 1, None), ("n", "-n", 1, None, "faces"),
    ("steps", "--steps", 2, None, "faces"), ("spp", "--spp", 1, None, "spp"),
    ("width", "--width", MIN_RENDER_SIDE_PX, None, "render_side_px"),
    ("height", "--height", MIN_RENDER_SIDE_PX, None, "render_side_px"),
    ("turntable", "--turntable", 0, None, "views"),
    ("resolution", "--resolution", MIN_FIT_RESOLUTION_PX, None, "fit_resolution_px"),
    ("components", "--components", 1, None, None), ("refine", "--refine", 0, None, "refine_steps"),
    ("ambient_spp", "--ambient-spp", 1, None, "spp"), ("workers", "--workers", 1, None, "workers"),
    ("retries", "--retries", 0, 100, None), ("rounds", "--rounds", 0, None, "rounds"),
)
FLOAT_ARGS = (  # attribute, flag, lowest, lowest excluded, highest, soft limit on the magnitude
    ("iterations_scale", "--iterations-scale", 0.0, True, None, "iterations_scale"),
    ("scale", "--scale", 0.0, False, None, "magnitude"), ("distance", "--distance", 0.0, False, None, "magnitude"),
    ("expression_scale", "--expression-scale", 0.0, False, None, "magnitude"),
    ("variance", "--variance", 0.0, True, 1.0, None),
)
INPUT_FILES = (  # attribute, argument as shown, what it must be
    ("a", "a", "a render-parameter JSON file"), ("b", "b", "a render-parameter JSON file"),
    ("face", "face", "a render-parameter JSON file"), ("env", "--env", "an environment map (EXR)"),
    ("scan", "scan", "a scan mesh (.obj, .ply or .glb)"),
    ("params", "params", "a render-parameter JSON file or a mesh"), ("schedule", "--schedule", "a schedule TOML file"),
)
INPUT_ARGS = ("a", "b", "face", "face_or_fit", "fit_dir", "env", "image", "images", "landmarks", "scan", "scene",
              "params", "schedule", "model", "input", "folder", "manifest", "blendshapes")
"""Every argument that names an input (an output may be none of them)."""


def _has(args, name: str) -> bool:
    return getattr(args, name, None) is not None


def validate(args) -> None:
    """Check a parsed command line before any work starts (see the module docstring).

    Raises:
        ArgumentError, MissingExtraError, InputFileError.
    """
    nl = bool(getattr(args, "no_limits", False))
    cmd = getattr(args, "command", "")
    _check_numbers(args, cmd, nl)
    _check_inputs(args, cmd, nl)
    _check_outputs(args, cmd)
    _check_outputs_are_not_inputs(args, cmd)


def _check_numbers(args, cmd: str, nl: bool) -> None:
    for attr, flag, lo, hi, soft in INT_ARGS:
        if _has(args, attr):
            check_int(flag, getattr(args, attr), lo, hi, soft_max=getattr(LIMITS, soft) if soft else None,
                      no_limits=nl)
    for attr, flag, lo, lo_open, hi, soft in FLOAT_ARGS:
        if _has(args, attr):
            check_float(flag, getattr(args, attr), lo, hi, lo_open=lo_open,
                        soft_abs_max=getattr(LIMITS, soft) if soft else None, no_limits=nl)
    if _has(args, "factor"):
        check_int("--factor (how many)", len(args.factor), 1, soft_max=LIMITS.faces, no_limits=nl)
        for f in args.factor:
            check_float("--factor", f, soft_abs_max=LIMITS.magnitude, no_limits=nl)
    for name in ("attribute", "expression"):
        if isinstance(getattr(args, name, None), list):
            _check_named_values(f"--{name}", getattr(args, name), nl)
    if _has(args, "texture_size") and not (cmd == "register" and args.texture_size == 0):  # register: 0 = none
        check_int("--texture-size", args.texture_size, 16, soft_max=LIMITS.render_side_px, no_limits=nl)
    if _has(args, "name") and cmd in ("edit", "caricature", "morph"):
        n = str(args.name)
        if not n or n in (".", "..") or "/" in n or "\\" in n or "\0" in n:
            raise ArgumentError("--name", "a plain file name without folders", repr(n))


def _check_named_values(arg: str, specs, no_limits: bool) -> None:
    for spec in specs:
        name, eq, s = str(spec).partition("=")
        if not name.strip():
            raise ArgumentError(arg, "NAME=VALUE, e.g. smile=1", repr(spec))
        try:
            value = float(s) if eq else 1.0
        except ValueError:
            raise ArgumentError(arg, "NAME=VALUE with a number, e.g. smile=1", repr(spec)) from None
        check_float(f"{arg} {name}", value, soft_abs_max=LIMITS.magnitude, no_limits=no_limits)


def _check_inputs(args, cmd: str, nl: bool) -> None:
    if _has(args, "model"):
        check_model_arg("model" if cmd == "info" else "--model", args.model)
    if cmd == "convert-model":
        check_model_arg("input", args.input)
        for attr, what in (("landmarks", "an eos landmark mapping (ibug_to_sfm.txt)"),
                           ("blendshapes", "an eos blendshapes file (.bin)")):
            if _has(args, attr):
                check_input_file(f"--{attr}", getattr(args, attr), what)
    for attr, shown, what in INPUT_FILES:
        if _has(args, attr):
            check_input_file(shown, getattr(args, attr), what)
    if _has(args, "scene"):
        check_input_file("--scene", scene_path(args.scene), "a Mitsuba scene file (.xml) or the name of a shipped "
                                                            f"scene ({', '.join(shipped_scenes())})")
    if _has(args, "image") and cmd != "fit":
        check_input_file("--image", args.image, "the fitted photo (PNG, JPEG or EXR)")
    if _has(args, "face_or_fit"):
        if Path(args.face_or_fit).is_dir():
            check_fit_folder("FACE_OR_FITDIR", args.face_or_fit)
        else:
            check_input_file("FACE_OR_FITDIR", args.face_or_fit, "a render-parameter JSON file or a fit folder")
    if _has(args, "fit_dir"):
        check_fit_folder("FITDIR", args.fit_dir)
    if cmd == "build-model":
        (_check_scan_folder if getattr(args, "register", False) else _check_exemplar_folder)(Path(args.folder))
    if cmd == "fit":
        check_fit_inputs(args.images, args.landmarks, no_limits=nl, detector=getattr(args, "detector", "auto") or "auto")
    if cmd == "fit-batch" and _has(args, "scheduler"):
        require_extra("--scheduler", "a Dask cluster", "dask", ("distributed",))


def _folder(f: Path, what: str) -> None:
    if not f.is_dir():
        raise InputFileError(f, what, "no such folder" if not f.exists() else "a file")


def _check_exemplar_folder(f: Path) -> None:
    _folder(f, "a folder of meshes or scans")
    found = sorted(q.name for q in f.iterdir() if q.is_file() and q.suffix.lower() in EXEMPLAR_SUFFIXES
                   and not q.name.startswith("."))
    if len(found) < 2:
        raise InputFileError(f, f"at least 2 exemplar files ({', '.join(EXEMPLAR_SUFFIXES)}) to build a PCA "
                                "model from", f"{len(found)}" + (f" ({found[0]})" if found else ""))


def _check_scan_folder(f: Path) -> None:
    """``build-model --register``: at least :data:`MIN_SCANS` scans, each with its landmark file."""
    _folder(f, "a folder of raw scans with their landmark files")
    scans = scan_files(f)
    with_landmarks = [s for s in scans if landmark_file(s) is not None]
    if len(with_landmarks) < MIN_SCANS:
        bare = [s.name for s in scans if landmark_file(s) is None]
        raise InputFileError(f, f"at least {MIN_SCANS} scans (.obj, .ply or .glb) each with a landmark file beside "
                                "it (SCAN.ljson or SCAN.txt) to bootstrap a model from",
                             f"{len(with_landmarks)} with landmarks among {len(scans)} scans"
                             + (f" (no landmarks: {', '.join(bare[:4])})" if bare else ""))


def _check_outputs(args, cmd: str) -> None:
    kind = OUTPUT_KINDS.get(cmd)
    out = getattr(args, "out", None)
    if cmd == "convert-model":
        check_output_file("output", args.output, (".npz",), need_bytes=1_000_000)
    elif out is None or kind is None:
        return
    elif kind == "folder":
        n = getattr(args, "n", None) or getattr(args, "steps", None) or len(getattr(args, "factor", None) or [1])
        check_output_folder("--out", out, need_bytes=int(n) * FACE_FILE_BYTES)
    elif kind == "batch-folder":
        check_output_folder("--out", out)
    elif kind == "result-folder-or-image" and Path(out).suffix.lower() in IMAGE_SUFFIXES:
        if getattr(args, "pose", None) or getattr(args, "turntable", 0):
            raise ArgumentError("--out", "a folder for the relit renders (--pose and --turntable write several "
                                         "images)", f"the image file name {out}")
        check_output_file("--out", out, IMAGE_SUFFIXES, need_bytes=FIT_OUTPUT_BYTES // 8)
    elif kind in ("result-folder", "result-folder-or-image"):
        n_img = len(getattr(args, "images", None) or [1]) * max(1, int(getattr(args, "turntable", 0) or 0) // 8)
        check_output_folder("--out", out, need_bytes=n_img * FIT_OUTPUT_BYTES, replaced_as_set=True)
    elif kind == "model-file":
        check_output_file("--out", out, (".npz",), need_bytes=1_000_000)
    elif kind == "render":
        views = int(getattr(args, "turntable", 0) or 0)
        w, h = getattr(args, "width", None) or 1024, getattr(args, "height", None) or 1024
        per_view = 16 * w * h  # float32 RGB EXR, uncompressed bound
        if views > 0:
            check_output_folder("--out", out, need_bytes=views * per_view)
        else:
            check_output_file("--out", out, (".png", ".exr"), need_bytes=per_view)


def _abs(p) -> Path:
    return Path(os.path.abspath(os.path.expanduser(str(p))))


def _inputs(args) -> list[tuple[str, Path]]:
    """(argument, absolute path) of every input the command names."""
    out = []
    for attr in INPUT_ARGS:
        v = getattr(args, attr, None)
        for x in (v if isinstance(v, (list, tuple)) else [v]):
            if x is not None and str(x) not in ("auto", "default", ""):
                out.append((attr, _abs(x)))
    return out


def face_names(args, cmd: str) -> list[str]:
    """The face names (file stems) ``sample``, ``morph``, ``caricature`` and ``edit FACE.json``
    write, each as a mesh and a JSON file: derived from the inputs' names (or ``--name``) so
    that the outputs of several inputs can share a folder."""
    if cmd == "sample":
        return [f"face_{i:03d}" for i in range(int(args.n))]
    if cmd == "morph":
        base = args.name or f"morph_{Path(args.a).stem}_{Path(args.b).stem}"
        return [f"{base}_{i:03d}" for i in range(int(args.steps))]
    if cmd == "caricature":
        base = args.name or Path(args.face).stem
        return [f"{base}_caricature_{f:+.2f}" for f in args.factor]
    if cmd == "edit":
        return [str(args.name)]
    return []


def sheet_name(args, cmd: str) -> str:
    """The contact sheet's file name of a ``--sheet`` (one per input where inputs may share a folder)."""
    if cmd == "sample":
        return "sheet.png"
    if cmd == "morph":
        return f"{args.name or f'morph_{Path(args.a).stem}_{Path(args.b).stem}'}_sheet.png"
    if cmd == "caricature":
        return f"{args.name or Path(args.face).stem}_caricature_sheet.png"
    return f"{args.name}_sheet.png"


def output_files(args, cmd: str) -> list[str]:
    """The names of the files a command adds to its ``--out`` folder."""
    if cmd == "edit" and _has(args, "face_or_fit") and Path(args.face_or_fit).is_dir():
        n = args.name
        return [f"{n}.png", f"{n}_face.png", f"{n}_render.png", f"{n}.json", f"{n}_mesh.obj", f"{n}_mesh.mtl",
                f"{n}_mesh.png", f"{n}_sheet.png"]
    fmt = getattr(args, "format", "ply")
    names = [f"{stem}.{ext}" for stem in face_names(args, cmd) for ext in (fmt, "json")]
    return names + ([sheet_name(args, cmd)] if getattr(args, "sheet", False) and names else [])


def _check_outputs_are_not_inputs(args, cmd: str) -> None:
    kind = OUTPUT_KINDS.get(cmd)
    out = getattr(args, "out", None) if cmd != "convert-model" else args.output
    if out is None or kind is None and cmd != "convert-model":
        return
    o = _abs(out)
    inputs = _inputs(args)
    replaced = kind in ("result-folder", "result-folder-or-image", "model-file", "render") or cmd == "convert-model"
    for arg, p in inputs:
        if o == p:
            raise ArgumentError("--out" if cmd != "convert-model" else "output",
                                "a location that is none of the command's inputs", f"{out} is the input {arg}")
        if replaced and o in p.parents and o.suffix.lower() not in IMAGE_SUFFIXES:
            raise ArgumentError("--out", "a folder that holds none of the command's inputs (it is replaced as a "
                                         "whole)", f"{out} holds the input {p}")
    if kind == "folder":
        names = set(output_files(args, cmd))
        for arg, p in inputs:
            if p.parent == o and p.name in names:
                raise ArgumentError("--out", f"a folder where the outputs ({', '.join(sorted(names)[:3])}, ...) "
                                             "replace none of the inputs", f"{out} holds the input {p.name}, "
                                                                           "which would be overwritten")
