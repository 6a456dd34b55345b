"""One validation layer for the command line: every argument and input checked before work starts.

:func:`validate` looks at a parsed command line (``argparse.Namespace``) and checks each
argument it knows by name, whatever the command (the checks themselves are
:mod:`mitsuface.checks`): numbers in range, input files present and readable, output
locations writable and of the right kind (a folder, or a file with a known suffix; not
under ``/proc``, ``/sys`` or ``/dev``; on a writable file system with room), and the
optional extras a command will need.  A failure raises
:class:`~mitsuface.checks.ArgumentError` (an argument) or
:class:`~mitsuface.io.errors.InputFileError` (a file), whose message names the argument or
file, what was expected and what was found; the CLI turns them into one line and exit
status 2.

New commands get these checks by using the same argument names (``--out``, ``--seed``,
``--spp``, ``--width`` ...); :data:`OUTPUT_KINDS` says what ``--out`` is for each command.
"""
from __future__ import annotations

from pathlib import Path

from .checks import (FACE_FILE_BYTES, FIT_OUTPUT_BYTES, LIMITS, MIN_FIT_RESOLUTION_PX, MIN_RENDER_SIDE_PX, SEED_LIMIT,
                     ArgumentError, check_fit_inputs, check_float, check_input_file, check_int, check_model_arg,
                     check_output_file, check_output_folder)
from .io.errors import InputFileError
from .io.exemplars import EXEMPLAR_SUFFIXES
from .results.folder import check_fit_folder

__all__ = ["validate", "OUTPUT_KINDS"]


OUTPUT_KINDS = {
    "sample": "folder", "morph": "folder", "caricature": "folder", "edit": "folder",
    "fit": "result-folder", "demo": "result-folder", "relight": "result-folder",
    "build-model": "model-file", "render": "render",
}
"""What ``--out`` is per command: a folder files are added to, a result folder replaced as
a set (``fit``), a model file, or a render (an image file, or a folder with --turntable)."""


# ------------------------------------------------------------------ numbers


# ------------------------------------------------------------------ files


# ------------------------------------------------------------------ extras


# ------------------------------------------------------------------ content


# ------------------------------------------------------------------ the layer
def _has(args, name: str) -> bool:
    return getattr(args, name, None) is not None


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


def validate(args) -> None:
    """Check a parsed command line before any work starts (see the module docstring).

    Raises:
        ArgumentError, MissingExtraError, InputFileError.
    """
    nl = bool(getattr(args, "no_limits", False))
    cmd = getattr(args, "command", "")
    # numbers, by argument name, whatever the command
    if _has(args, "seed"):
        check_int("--seed", args.seed, 0, SEED_LIMIT - 1)
    if _has(args, "n"):
        check_int("-n", args.n, 1, soft_max=LIMITS.faces, no_limits=nl)
    if _has(args, "steps"):
        check_int("--steps", args.steps, 2, soft_max=LIMITS.faces, no_limits=nl)
    if _has(args, "spp"):
        check_int("--spp", args.spp, 1, soft_max=LIMITS.spp, no_limits=nl)
    for name in ("width", "height"):
        if _has(args, name):
            check_int(f"--{name}", getattr(args, name), MIN_RENDER_SIDE_PX, soft_max=LIMITS.render_side_px,
                      no_limits=nl)
    if _has(args, "turntable"):
        check_int("--turntable", args.turntable, 0, soft_max=LIMITS.views, no_limits=nl)
    if _has(args, "resolution"):
        check_int("--resolution", args.resolution, MIN_FIT_RESOLUTION_PX, soft_max=LIMITS.fit_resolution_px,
                  no_limits=nl)
    if _has(args, "iterations_scale"):
        check_float("--iterations-scale", args.iterations_scale, 0.0, lo_open=True,
                    soft_abs_max=LIMITS.iterations_scale, no_limits=nl)
    for name in ("scale", "distance", "expression_scale"):
        if _has(args, name):
            check_float(f"--{name.replace('_', '-')}", getattr(args, name), 0.0, soft_abs_max=LIMITS.magnitude,
                        no_limits=nl)
    if _has(args, "factor"):
        check_int("--factor (how many)", len(args.factor), 1, soft_max=LIMITS.faces, no_limits=nl)
        for f in args.factor:
            check_float("--factor", f, soft_abs_max=LIMITS.magnitude, no_limits=nl)
    if _has(args, "components"):
        check_int("--components", args.components, 1)
    if _has(args, "variance"):
        check_float("--variance", args.variance, 0.0, 1.0, lo_open=True)
    for name in ("attribute", "expression"):
        if isinstance(getattr(args, name, None), list):
            _check_named_values(f"--{name}", getattr(args, name), nl)
    if _has(args, "texture_size"):
        if not (cmd == "register" and args.texture_size == 0):  # register: 0 = no texture map
            check_int("--texture-size", args.texture_size, 16, soft_max=LIMITS.render_side_px, no_limits=nl)
    if _has(args, "refine"):
        check_int("--refine", args.refine, 0, soft_max=LIMITS.refine_steps, no_limits=nl)
    if _has(args, "ambient_spp"):
        check_int("--ambient-spp", args.ambient_spp, 1, soft_max=LIMITS.spp, no_limits=nl)
    if _has(args, "name") and cmd in ("edit",):
        n = str(args.name)
        if not n or n in (".", "..") or "/" in n or "\\" in n or "\0" in n:
            raise ArgumentError("--name", "a plain file name without folders", repr(n))
    # inputs
    if _has(args, "model") and cmd != "info":
        check_model_arg("--model", args.model)
    if cmd == "info" and _has(args, "model"):
        check_model_arg("model", args.model)
    if cmd == "convert-model":
        check_model_arg("input", args.input)
    for name in ("a", "b", "face"):
        if _has(args, name):
            check_input_file(name, getattr(args, name), "a render-parameter JSON file")
    if _has(args, "face_or_fit"):
        if Path(args.face_or_fit).is_dir():
            check_fit_folder("FACE_OR_FITDIR", args.face_or_fit)
        else:
            check_input_file("FACE_OR_FITDIR", args.face_or_fit, "a render-parameter JSON file or a fit folder")
    if _has(args, "fit_dir"):
        check_fit_folder("FITDIR", args.fit_dir)
    for name, what in (("env", "an environment map (EXR)"), ("image", "the fitted photo (PNG, JPEG or EXR)")):
        if _has(args, name) and cmd != "fit":
            check_input_file(f"--{name}", getattr(args, name), what)
    if _has(args, "scan"):
        check_input_file("scan", args.scan, "a scan mesh (.obj, .ply or .glb)")
    if _has(args, "scene"):
        check_input_file("--scene", args.scene, "a Mitsuba scene file (.xml)")
    if _has(args, "params"):
        check_input_file("params", args.params, "a render-parameter JSON file or a mesh")
    if _has(args, "schedule"):
        check_input_file("--schedule", args.schedule, "a schedule TOML file")
    if cmd == "build-model" and _has(args, "folder"):
        f = Path(args.folder)
        if not f.is_dir():
            raise InputFileError(f, "a folder of meshes or scans", "no such folder" if not f.exists() else "a file")
        found = sorted(q.name for q in f.iterdir() if q.is_file() and q.suffix.lower() in EXEMPLAR_SUFFIXES
                       and not q.name.startswith("."))
        if len(found) < 2:
            raise InputFileError(f, f"at least 2 exemplar files ({', '.join(EXEMPLAR_SUFFIXES)}) to build a PCA "
                                    "model from", f"{len(found)}" + (f" ({found[0]})" if found else ""))
    if cmd == "fit":
        check_fit_inputs(args.images, args.landmarks, no_limits=nl, detector=getattr(args, "detector", "auto") or "auto")
    # outputs
    kind = OUTPUT_KINDS.get(cmd)
    out = getattr(args, "out", None)
    if cmd == "convert-model":
        check_output_file("output", args.output, (".npz",), need_bytes=1_000_000)
    elif out is None or kind is None:
        pass
    elif kind == "folder":
        n = getattr(args, "n", None) or getattr(args, "steps", None) or len(getattr(args, "factor", None) or [1])
        check_output_folder("--out", out, need_bytes=int(n) * FACE_FILE_BYTES)
    elif kind == "result-folder":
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
