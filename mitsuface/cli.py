"""The ``mitsuface`` command line.  Every command calls the library; no logic lives here.

Bad input gives one line ``mitsuface: error: FILE: expected ..., found ...`` (or
``ARGUMENT: expected ..., found ...``) and exit status 2; every argument and input is
checked before work starts (:mod:`mitsuface.validate`), and nothing already in the output
location is overwritten in that case.  Any other failure is one line too, with a hint to
rerun with ``--debug`` for the traceback (exit status 1).  SIGINT/SIGTERM remove temporary
files and exit 130/143.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

_IMPORTED = time.perf_counter()

import numpy as np  # noqa: E402

__all__ = ["main"]


# ----------------------------------------------------------------- helpers
def _model(path, **kw):
    from .data import load_default_model
    from .io.formats import load_any_model

    return load_default_model() if path in (None, "default") else load_any_model(path, **kw)


def _variant(args):
    from .render.variant import choose_variant, set_deterministic

    v = choose_variant(getattr(args, "variant", "auto"))
    if getattr(args, "deterministic", False):
        set_deterministic()
    return v


def _save_face(model, c, out: Path, name: str, fmt: str) -> Path:
    from .io.mesh import save_mesh
    from .params import RenderParameters

    path = out / f"{name}.{fmt}"
    save_mesh(path, model.vertices(c), model.triangles, colors=model.colors(c),
              texcoords=model.texcoords if fmt == "obj" else None,
              face_texcoords=model.face_texcoords if fmt == "obj" else None)
    RenderParameters(coefficients=c, model_id=model.id).save(out / f"{name}.json")
    return path


def _write_faces(model, args, faces, notes=None) -> None:
    """Write each coefficient set under the command's face names (:func:`mitsuface.validate.face_names`)
    as a mesh + JSON (printing each path and its note), and with ``--sheet`` a contact sheet."""
    from .validate import face_names, sheet_name

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for i, (name, c) in enumerate(zip(face_names(args, args.command), faces)):
        print(f"{_save_face(model, c, out, name, args.format)}{notes[i] if notes else ''}")
    if args.sheet:
        print(_sheet(model, faces, out / sheet_name(args, args.command)))


def _load_coefficients(model, path):
    from .checks import load_params

    return load_params(path, model)


def _sheet(model, coeffs, path: Path) -> Path:
    """A PNG contact sheet (numpy preview renderer: needs no Mitsuba)."""
    from .io.image import write_png
    from .model.preview import contact_sheet

    return write_png(path, contact_sheet(model, coeffs, size=256))


def _named_values(specs, flag: str) -> dict[str, float]:
    out = {}
    for spec in specs or []:
        name, eq, s = spec.partition("=")
        try:
            out[name.strip()] = float(s) if eq else 1.0
        except ValueError:
            raise ValueError(f"{flag} {spec!r}: expected NAME=NUMBER") from None
    return out


def _seconds_since_start() -> float:
    """How long this process has run (Linux: from its start time; elsewhere from the import
    of this module, which leaves out the interpreter's own start)."""
    try:
        fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        return max(0.0, uptime - int(fields[19]) / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return time.perf_counter() - _IMPORTED


def _reconstruction_spp(args) -> int:
    """``--spp`` of ``relight`` and ``edit FITDIR``, or their default (``results.relight.RECONSTRUCTION_SPP``)."""
    from .results.relight import RECONSTRUCTION_SPP

    return RECONSTRUCTION_SPP if args.spp is None else args.spp


# ----------------------------------------------------------------- progress on stderr
_ACTIVE: list = []
"""Progress displays that may have left a line open (closed before an error is printed)."""


class ProgressBar:
    """``progress(stage, fraction)`` callbacks as a bar on stderr: redrawn in place on a
    terminal, one plain line per stage elsewhere (logs and CI get no ``\\r`` frames)."""

    def __init__(self, enabled: bool = True, stream=None):
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.stage = None
        self.open = False
        _ACTIVE.append(self)

    def fraction(self, stage: str, frac: float) -> None:
        if not self.enabled:
            return
        if self.tty:
            print(f"\r{stage:>10s} {'#' * int(frac * 30):<30s} {frac * 100:5.1f}%", end="", file=self.stream)
            self.open = True
        elif stage != self.stage:
            print(f"{stage} ...", file=self.stream)
        self.stage = stage

    def close(self) -> None:
        if self.open:
            print(file=self.stream)
            self.open = False


class PhaseLog:
    """A fit's progress on stderr: each stage's iterations (a bar on a terminal, one line per
    stage elsewhere), then one line per output phase with its time."""

    def __init__(self, enabled: bool = True, stream=None):
        self.bar = ProgressBar(enabled, stream)

    def fit_event(self, ev) -> None:
        b = self.bar
        if not b.enabled:
            return
        n = ev.iteration + 1
        if b.tty:
            bar = "#" * int(30 * n / max(ev.iterations, 1))
            print(f"\r{ev.stage:>9s} [{bar:<30s}] {n:4d}/{ev.iterations}  E={ev.energy:10.2f}  {ev.elapsed_s:6.1f}s",
                  end="", file=b.stream)
            b.open = n != ev.iterations
            if n == ev.iterations:
                print(file=b.stream)
        else:  # a log: one line as a stage starts, one as it ends
            if ev.stage != b.stage:
                b.stage = ev.stage
                print(f"{ev.stage:>9s}: started, {ev.iterations} iterations", file=b.stream, flush=True)
            if n == ev.iterations:
                print(f"{ev.stage:>9s}: {ev.iterations} iterations  E={ev.energy:10.2f}  {ev.elapsed_s:6.1f}s",
                      file=b.stream, flush=True)

    def phase(self, name: str, seconds: float) -> None:
        if self.bar.enabled:
            self.bar.close()
            print(f"{name:>24s} {seconds:6.1f}s", file=self.bar.stream, flush=True)

    def close(self) -> None:
        self.bar.close()


def _end_progress_line() -> None:
    for d in _ACTIVE:
        d.close()


# ----------------------------------------------------------------- parser
ATTRIBUTE_HELP = ("NAME=STRENGTH in standard deviations (repeatable); the shipped model's attributes: fullness, "
                  "face_length (shape) and smile, frown, mouth_open (expression); `mitsuface info` lists a model's")


def _model_arg(p):
    p.add_argument("--model", default=None, metavar="MODEL",
                   help="model file (.npz, BFM .mat/.h5, eos .bin); default: the shipped ICT-FaceKit model")


def _face_output_args(p, what: str):
    p.add_argument("--format", choices=("ply", "obj", "glb"), default="ply", help="mesh format (default ply)")
    p.add_argument("--sheet", action="store_true", help="also write a PNG contact sheet")
    p.add_argument("--out", required=True, metavar="DIR", help=f"folder the {what} are added to (made if missing)")


def _variant_arg(p):
    p.add_argument("--variant", default="auto", metavar="VARIANT",
                   help="Mitsuba variant: auto (cuda_ad_rgb with a GPU, else llvm_ad_rgb), llvm, cuda, or a full name")


def _add_face_commands(sub) -> None:
    p = sub.add_parser("info", help="what a model file holds")
    p.add_argument("model", nargs="?", default=None, metavar="MODEL", help="model file (default: the shipped model)")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("sample", help="random faces from the model's prior")
    _model_arg(p)
    p.add_argument("-n", type=int, default=8, metavar="N", help="how many faces (default 8)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--scale", type=float, default=1.0, help="std of the coefficients (1 = the prior)")
    p.add_argument("--distance", type=float, default=None, help="put each face at this Mahalanobis distance")
    p.add_argument("--expression-scale", type=float, default=0.0, help="strength of a random expression (default 0)")
    p.add_argument("--average", action="store_true", help="write the average face")
    _face_output_args(p, "faces (face_NNN.ply + .json)")
    p.set_defaults(func=cmd_sample)

    p = sub.add_parser("morph", help="morph between two faces (coefficient JSON files)")
    _model_arg(p)
    p.add_argument("a", metavar="A.json", help="the first face's coefficients")
    p.add_argument("b", metavar="B.json", help="the second face's coefficients")
    p.add_argument("--steps", type=int, default=5, metavar="N", help="faces from A to B, both included (default 5)")
    p.add_argument("--name", default=None, help="file stem of the faces (default morph_A_B)")
    _face_output_args(p, "faces (NAME_NNN.ply + .json)")
    p.set_defaults(func=cmd_morph)

    p = sub.add_parser("caricature", help="caricatures (factor > 1) and anti-faces (factor -1)")
    _model_arg(p)
    p.add_argument("face", metavar="FACE.json", help="the face's coefficients")
    p.add_argument("--factor", type=float, nargs="+", default=[-1.0, 0.5, 1.5, 2.0], metavar="F",
                   help="scale(s) of the face's difference from the mean: -1 anti-face, > 1 caricature "
                        "(default -1 0.5 1.5 2)")
    p.add_argument("--name", default=None, help="file stem of the outputs (default: FACE's, e.g. "
                                                "face_000_caricature_+1.50.ply)")
    _face_output_args(p, "faces")
    p.set_defaults(func=cmd_caricature)

    p = sub.add_parser("edit", help="apply attributes: --attribute fullness=2 --attribute smile=1 "
                       "(to a coefficient JSON, or to a fit folder: rendered into the photo)")
    _model_arg(p)
    p.add_argument("face_or_fit", metavar="FACE_OR_FITDIR",
                   help="coefficient JSON, or a folder written by `mitsuface fit` (textured, into the photo)")
    p.add_argument("--attribute", action="append", default=None, metavar="NAME=S", help=ATTRIBUTE_HELP)
    p.add_argument("--expression", action="append", default=None, metavar="NAME=W",
                   help="FITDIR form: BLENDSHAPE=W (e.g. jawOpen=0.5, mouthSmile=0.8) or smile/frown/mouth_open")
    p.add_argument("--no-keep-others", action="store_true",
                   help="let an attribute change the others too (default: orthogonalised against them)")
    p.add_argument("--format", choices=("ply", "obj", "glb"), default="ply", help="mesh format of FACE.json's edit")
    p.add_argument("--name", default="edited", help="file stem of the outputs (default edited)")
    p.add_argument("--sheet", action="store_true",
                   help="FITDIR form: NAME_sheet.png, the original and the edit side by side, labelled")
    p.add_argument("--spp", type=int, default=None,
                   help="FITDIR form: samples per pixel (default 128; the coefficient form does not render)")
    _variant_arg(p)
    p.add_argument("--out", required=True, metavar="DIR", help="folder the outputs are added to")
    p.set_defaults(func=cmd_edit)


def _add_reconstruction_commands(sub) -> None:
    p = sub.add_parser("texture", help="extract the illumination-corrected texture of an earlier fit again")
    _model_arg(p)
    p.add_argument("fit_dir", metavar="FITDIR", help="a folder written by `mitsuface fit` (its texture is replaced)")
    p.add_argument("--texture-size", type=int, default=None,
                   help="texture side (texels; default: as the fit folder's texture.json records, 1024 for a fit)")
    p.add_argument("--symmetric", action=argparse.BooleanOptionalAction, default=None,
                   help="fill unseen texels from their mirror image first (default: as recorded)")
    p.add_argument("--ambient-spp", type=int, default=None,
                   help="samples of the ambient shading render (default: as recorded, 16 for a fit)")
    p.add_argument("--image", default=None, help="the fitted photo, if not where summary.json says")
    p.add_argument("--refine", type=int, default=0, metavar="N",
                   help="N steps of differentiable refinement of the texture against the photos (default 0)")
    _variant_arg(p)
    p.set_defaults(func=cmd_texture)

    p = sub.add_parser("relight", help="relight / re-pose a fit's textured reconstruction (path traced)")
    _model_arg(p)
    p.add_argument("fit_dir", metavar="FITDIR", help="a folder written by `mitsuface fit`")
    p.add_argument("--out", required=True, metavar="DIR_OR_IMAGE",
                   help="a folder for every output (replaced as a set), or an image file (.png, .exr) for the "
                        "relit photo alone")
    p.add_argument("--scene", default=None, help="a Mitsuba scene file with the $face hook, or a shipped scene's name: "
                                                 "studio, envmap, objects")
    p.add_argument("--env", default=None, help="a lat-long environment map (EXR)")
    p.add_argument("--light", action="append", default=None, metavar="AZ,EL[,R,G,B]",
                   help="a directional light, degrees (repeatable; write --light=-40,10 for a negative azimuth); "
                        "without RGB the fitted light's mean irradiance, white")
    p.add_argument("--pose", action="append", default=None, metavar="yaw=DEG,pitch=DEG[,roll=DEG]",
                   help="also render the face in this pose (repeatable)")
    p.add_argument("--turntable", type=int, default=0, metavar="N",
                   help="also render N views with the yaw swept over -75..+75 degrees (default 0)")
    p.add_argument("--spp", type=int, default=None, help="samples per pixel (default 128)")
    _variant_arg(p)
    p.set_defaults(func=cmd_relight)


def _add_model_commands(sub) -> None:
    p = sub.add_parser("build-model", help="PCA model from a folder of meshes or cylindrical scans")
    p.add_argument("folder", metavar="FOLDER", help="exemplars in correspondence (PLY/OBJ/GLB or cylinder .npz), or "
                                                    "raw scans with --register")
    p.add_argument("--out", required=True, metavar="MODEL.npz", help="the model file to write")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--components", type=int, default=None, help="components to keep (default: all)")
    g.add_argument("--variance", type=float, default=None, help="variance fraction to keep, e.g. 0.98")
    p.add_argument("--name", default="custom", help="the model's name in its metadata")
    p.add_argument("--units", default="mm", help="the exemplars' length unit (default mm)")
    p.add_argument("--register", action="store_true",
                   help="the folder holds raw scans (+ SCAN.ljson/.txt landmarks): register them first")
    p.add_argument("--rounds", type=int, default=1, help="with --register: bootstrapping rounds (default 1)")
    p.add_argument("--method", choices=("nicp", "flow", "none"), default="nicp",
                   help="with --register: the non-rigid refinement (default nicp)")
    _model_arg(p)
    p.set_defaults(func=cmd_build_model)

    p = sub.add_parser("register", help="bring a 3D scan into the model's correspondence")
    _model_arg(p)
    p.add_argument("scan", help="scan mesh (.obj with .mtl/texture, .ply with colours, .glb)")
    p.add_argument("--landmarks", required=True, help="68 3D landmarks (.ljson or x y z text), or 'auto'")
    p.add_argument("--method", choices=("nicp", "flow", "none"), default="nicp",
                   help="non-rigid refinement: optimal-step NICP (default), optic flow on cylindrical maps, none")
    p.add_argument("--texture-size", type=int, default=1024, help="UV texture map side in pixels (0: none)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--out", required=True, metavar="DIR", help="folder the registration's files are added to")
    p.set_defaults(func=cmd_register)

    p = sub.add_parser("convert-model", help="convert BFM/eos/mitsuface models to the mitsuface format")
    p.add_argument("input", metavar="INPUT", help="BFM 2009 .mat, BFM 2017/2019 .h5, eos .bin or mitsuface .npz")
    p.add_argument("output", metavar="OUTPUT.npz", help="the mitsuface model file to write")
    p.add_argument("--landmarks", default=None, metavar="MAPPING",
                   help="eos models: the iBUG landmark mapping (ibug_to_sfm.txt), so that photos can be fitted")
    p.add_argument("--blendshapes", default=None, metavar="FILE",
                   help="eos models: the expression blendshapes file (expression_blendshapes_3448.bin)")
    p.add_argument("--float16", action="store_true", help="store the bases as float16 (half the size)")
    p.set_defaults(func=cmd_convert_model)

    p = sub.add_parser("render", help="render a face into a Mitsuba scene file")
    _model_arg(p)
    p.add_argument("params", help="render-parameter/coefficient JSON, or a mesh (.ply)")
    p.add_argument("--scene", required=True, help="a Mitsuba scene file with the $face hook, or a shipped scene's "
                                                  "name: studio, envmap, objects")
    p.add_argument("--out", required=True, help=".exr/.png, or a folder with --turntable")
    p.add_argument("--spp", type=int, default=64, help="samples per pixel (default 64)")
    p.add_argument("--width", type=int, default=None, help="image width (default: the scene's)")
    p.add_argument("--height", type=int, default=None, help="image height (default: the scene's)")
    p.add_argument("--turntable", type=int, default=0, metavar="N", help="render N views around the face")
    _variant_arg(p)
    p.add_argument("--deterministic", action="store_true",
                   help="bitwise-reproducible output: Dr.Jit on one thread (slower)")
    p.set_defaults(func=cmd_render)


def _fit_args(p, out_help: str) -> None:
    _model_arg(p)
    p.add_argument("--renderer", choices=("pbr", "phong"), default="pbr",
                   help="pbr: Mitsuba's physically based renderer (default); phong: the paper's baseline")
    p.add_argument("--schedule", default=None, help="schedule TOML file (default: the built-in stages)")
    p.add_argument("--set", dest="schedule_set", action="append", default=None, metavar="STAGE.KEY=VALUE",
                   help="edit the schedule (repeatable; STAGE may be '*'), e.g. --set align.shape_gate=none "
                        "lets the image move the whole shape (for renders of the model itself)")
    p.add_argument("--resolution", type=int, default=256, help="final fitting resolution (px, default 256)")
    p.add_argument("--iterations-scale", type=float, default=1.0, help="scale every stage's iterations")
    p.add_argument("--seed", type=int, default=0, help="seed of the Monte Carlo renders (default 0)")
    p.add_argument("--spp", type=int, default=32, help="samples per pixel of the output renders (default 32)")
    _variant_arg(p)
    p.add_argument("--deterministic", action="store_true",
                   help="bitwise-identical results for a seed: Dr.Jit on one thread (slower, see README)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--out", required=True, metavar="DIR", help=out_help)


def _photo_args(p) -> None:
    p.add_argument("--detector", choices=("auto", "mediapipe", "dlib"), default="auto",
                   help="landmark detector for --landmarks auto (auto: MediaPipe, else the dlib extra)")
    p.add_argument("--allow-grey", action="store_true", help="accept grey photos (colour contrast starts at 0)")
    p.add_argument("--force", action="store_true",
                   help="fit given landmarks even where the detector finds no face near them")


def _add_fit_commands(sub) -> None:
    p = sub.add_parser("fit", help="fit the model to one or more photos of one person")
    p.add_argument("images", nargs="+", metavar="PHOTO", help="photos of one person (PNG, JPEG or EXR)")
    p.add_argument("--landmarks", nargs="+", default=None, metavar="PTS",
                   help=".pts per photo (iBUG 68), or 'auto' (detected); default auto")
    _photo_args(p)
    _fit_args(p, "the fit folder (replaced as a set)")
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("demo", help="fit the default model to the bundled portrait")
    _fit_args(p, "the fit folder (replaced as a set)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("fit-batch", help="fit a dataset: a CSV manifest (image,landmarks,person) or a folder "
                       "of images; resumable, on local warm workers or a Dask cluster")
    p.add_argument("manifest", metavar="MANIFEST", help="CSV file (image,landmarks,person) or a folder of images")
    p.add_argument("--landmarks", choices=("auto",), default=None,
                   help="detect the landmarks of images without a .pts (default: the .pts beside each image)")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per 2 cores)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run the jobs on this Dask distributed scheduler instead of local workers")
    p.add_argument("--retries", type=int, default=2, help="retries of a job that raised or whose worker died")
    _photo_args(p)
    _fit_args(p, "the batch folder: one fit folder per job, results.csv/json, report.html")
    p.set_defaults(func=cmd_fit_batch)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mitsuface", description=__doc__.splitlines()[0], allow_abbrev=False)
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_face_commands(sub)
    _add_reconstruction_commands(sub)
    _add_model_commands(sub)
    _add_fit_commands(sub)
    for p in sub.choices.values():
        p.allow_abbrev = False
    _add_common_flags(ap, sub)
    return ap


# ----------------------------------------------------------------- commands: faces
def cmd_info(args) -> int:
    m = _model(args.model)
    print(json.dumps(m.describe(), indent=1))
    return 0


def cmd_sample(args) -> int:
    from .model.synthesis import at_distance, average_face, random_face

    m = _model(args.model)
    rng = np.random.default_rng(args.seed)
    faces = []
    for _ in range(args.n):
        c = average_face(m) if args.average else random_face(m, rng, scale=args.scale,
                                                             expression_scale=args.expression_scale)
        if args.distance is not None and not args.average:
            c = at_distance(c, args.distance)
        faces.append(c)
    _write_faces(m, args, faces, [f"  Mahalanobis {m.mahalanobis(c):.2f}  log-prior {m.log_prior(c):.1f}"
                                  for c in faces])
    return 0


def cmd_morph(args) -> int:
    from .model.synthesis import morph

    m = _model(args.model)
    a = _load_coefficients(m, args.a).coefficients
    b = _load_coefficients(m, args.b).coefficients
    _write_faces(m, args, [morph(a, b, float(t)) for t in np.linspace(0.0, 1.0, args.steps)])
    return 0


def cmd_caricature(args) -> int:
    from .model.synthesis import caricature

    m = _model(args.model)
    c = _load_coefficients(m, args.face).coefficients
    _write_faces(m, args, [caricature(c, f) for f in args.factor])
    return 0


def cmd_edit(args) -> int:
    from .model.synthesis import apply_attribute

    m = _model(args.model)
    if Path(args.face_or_fit).is_dir():  # FITDIR form: edit the textured reconstruction, into the photo
        _variant(args)
        from .results.edit import edit_fit
        from .results.folder import read_fit_folder

        fd = read_fit_folder(args.face_or_fit, m)
        files = edit_fit(m, fd, args.out, attributes=_named_values(args.attribute, "--attribute"),
                         expressions=_named_values(args.expression, "--expression"), sheet=args.sheet,
                         spp=_reconstruction_spp(args), name=args.name)
        for f in files.values():
            print(f)
        return 0
    if not args.attribute:
        raise ValueError("edit FACE.json needs at least one --attribute NAME=STRENGTH")
    if args.expression:
        raise ValueError("--expression needs the FITDIR form (edit FITDIR --expression smile=0.8)")
    p = _load_coefficients(m, args.face_or_fit)
    c = p.coefficients
    for name, strength in _named_values(args.attribute, "--attribute").items():
        c = apply_attribute(m, c, name, strength, keep_others=not args.no_keep_others)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(_save_face(m, c, out, args.name, args.format))
    p.replace(coefficients=c, model_id=m.id).save(out / f"{args.name}.json")
    return 0


# ----------------------------------------------------------------- commands: reconstructions
def cmd_texture(args) -> int:
    _variant(args)
    from .results.write import redo_fit_texture

    m = _model(args.model)
    given = {"resolution": args.texture_size, "symmetric_fill": args.symmetric, "ambient_spp": args.ambient_spp}
    overrides = {k: v for k, v in given.items() if v is not None}
    for f in redo_fit_texture(m, args.fit_dir, overrides=overrides, image=args.image, refine=args.refine).values():
        print(f)
    ref = json.loads((Path(args.fit_dir) / "texture.json").read_text()).get("refine")
    if ref and not ref["kept"]:
        e, sp = ref["image_errors"], ref["speckle_fraction"]
        print(f"note: the refinement was not kept (image error {e[0]:.3g} -> {e[-1]:.3g}, isolated texels "
              f"{sp[0]:.2%} -> {sp[1]:.2%}); the texture is the extraction's", file=sys.stderr)
    return 0


def cmd_relight(args) -> int:
    _variant(args)
    from .data import scene_path
    from .render.relight import Light
    from .results.folder import read_fit_folder
    from .results.relight import parse_pose, relight_fit

    m = _model(args.model)
    fd = read_fit_folder(args.fit_dir, m)
    lights = [Light.parse(s) for s in args.light] if args.light else None
    poses = [parse_pose(s) for s in args.pose or []]
    scene = None if args.scene is None else scene_path(args.scene)
    for f in relight_fit(m, fd, args.out, lights=lights, envmap=args.env, scene=scene, poses=poses,
                         turntable=args.turntable, spp=_reconstruction_spp(args)).values():
        print(f)
    return 0


# ----------------------------------------------------------------- commands: models and scans
def cmd_register(args) -> int:
    from .scans.outputs import register_file
    from .scans.register import RegistrationSettings

    bar = ProgressBar(enabled=not args.quiet)
    settings = RegistrationSettings(method=args.method, texture_size=args.texture_size)
    reg, files = register_file(args.scan, args.landmarks, Path(args.out), _model(args.model), settings=settings,
                               progress=bar.fraction if bar.enabled else None)
    bar.close()
    for name in sorted(files):
        print(files[name])
    print(json.dumps(reg.metrics, indent=1))
    return 0


def cmd_build_model(args) -> int:
    from .io.model_file import save_model
    from .model.build import build_model

    bar = ProgressBar()
    meta = {"name": args.name, "units": args.units}
    if args.register:
        from .scans.bootstrap import build_model_from_scans

        m, report = build_model_from_scans(args.folder, _model(args.model), rounds=args.rounds,
                                           n_components=args.components, variance_fraction=args.variance,
                                           method=args.method, progress=bar.fraction, metadata=meta)
        bar.close()
        for line in report:
            print(line, file=sys.stderr)
    else:
        from .io.exemplars import load_exemplars

        m = build_model(load_exemplars(args.folder, progress=bar.fraction), n_components=args.components,
                        variance_fraction=args.variance, progress=bar.fraction,
                        metadata={**meta, "provenance": f"built from {args.folder}"})
        bar.close()
    print(save_model(m, args.out))
    print(json.dumps(m.describe(), indent=1))
    return 0


def cmd_convert_model(args) -> int:
    from .io.model_file import save_model

    m = _model(args.input, landmarks=args.landmarks, blendshapes=args.blendshapes)
    print(save_model(m, args.output, basis_dtype=np.float16 if args.float16 else np.float32))
    if not m.has_ibug68:
        k = len(m.landmark_names)
        print(f"note: {args.output} has {k} of the 68 iBUG landmarks, so photos cannot be fitted with it"
              + (" (give an eos model its ibug_to_sfm.txt with --landmarks)" if args.landmarks is None
                 else " (the mapping names no more)"), file=sys.stderr)
    return 0


def cmd_render(args) -> int:
    m = _model(args.model)
    src = Path(args.params)
    face = _load_coefficients(m, src) if src.suffix.lower() == ".json" else src
    _variant(args)
    from .data import scene_path
    from .io.image import write_exr, write_png
    from .render.scene_file import render_in_scene
    from .results.relight import contact_sheet

    images = render_in_scene(m, face, scene_path(args.scene), spp=args.spp, width=args.width, height=args.height,
                             turntable=args.turntable)
    out = Path(args.out)
    if len(images) == 1:
        path = write_exr(out, images[0]) if out.suffix.lower() == ".exr" else write_png(out, images[0])
        print(path)
        if out.suffix.lower() == ".exr":
            print(write_png(out.with_suffix(".png"), images[0]))
    else:
        out.mkdir(parents=True, exist_ok=True)
        for i, img in enumerate(images):
            write_exr(out / f"view_{i:03d}.exr", img)
        print(write_png(out / "turntable.png", contact_sheet(images, background=0.0)))
    return 0


# ----------------------------------------------------------------- commands: fits
def _run_fit(args, images, landmarks, out) -> int:
    from .checks import check_fit_inputs
    from .results.run import FitOptions, fit_and_write, fit_schedule, load_photos

    # every input is read and checked before the variant is chosen and the fit starts
    options = FitOptions.from_args(args)
    lms = check_fit_inputs(images, landmarks, no_limits=args.no_limits, detector=options.detector)
    schedule = fit_schedule(options)
    photos = load_photos(images, lms, options)
    m = _model(args.model)
    _variant(args)
    log = PhaseLog(enabled=not args.quiet)
    files, summary = fit_and_write(m, photos, images, out, options, schedule, callback=log.fit_event,
                                   on_phase=log.phase, startup_s=_seconds_since_start())
    log.close()
    for name in sorted(files):
        print(files[name])
    print(json.dumps(summary, indent=1))
    return 0


def cmd_fit(args) -> int:
    return _run_fit(args, args.images, args.landmarks, args.out)


def cmd_demo(args) -> int:
    from .data import data_path

    args.allow_grey = False
    args.no_limits = getattr(args, "no_limits", False)
    return _run_fit(args, [data_path("astronaut.png")], [str(data_path("astronaut.pts"))], args.out)


def cmd_fit_batch(args) -> int:
    """Exit status 0 when every job is done (or was complete already), 1 when some failed; a bad
    input or a refused worker (another mitsuface, or one that cannot see the files) raises before
    any job, which :func:`main` turns into one line and exit status 2."""
    from .batch.coordinator import fit_batch
    from .batch.manifest import read_manifest
    from .results.run import FitOptions

    jobs = read_manifest(args.manifest, landmarks=args.landmarks)
    res = fit_batch(jobs, args.out, options=FitOptions.from_args(args), executor=args.scheduler,
                    workers=args.workers, retries=args.retries, progress=not args.quiet)
    for name in sorted(res.files):
        print(res.files[name])
    print(json.dumps({"counts": res.counts, "wall_s": res.wall_s, "failed": res.failed}))
    return 1 if res.failed else 0


def _add_common_flags(ap: argparse.ArgumentParser, sub) -> None:
    """--debug and --no-limits on the main parser and every subcommand (also ones added later)."""
    debug_help = "show the traceback of an unexpected error"
    ap.add_argument("--debug", action="store_true", help=debug_help)
    ap.add_argument("--no-limits", action="store_true", help="lift the limits against runaway work")
    for p in sub.choices.values():
        opts = {o for a in p._actions for o in a.option_strings}
        if "--debug" not in opts:
            p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=debug_help)
        if "--no-limits" not in opts:
            p.add_argument("--no-limits", action="store_true", default=argparse.SUPPRESS,
                           help="lift the limits on counts, samples, views and resolutions (see mitsuface.validate)")


# ----------------------------------------------------------------- faults and signals
class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived; carries the signal number."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


_SIGNAL_SEEN: list[int] = []


def _on_signal(signum, frame) -> None:
    _SIGNAL_SEEN.append(signum)
    for sig in (signal.SIGINT, signal.SIGTERM):  # let the clean-up run to its end
        signal.signal(sig, signal.SIG_IGN)
    raise Interrupted(signum)


def _install_signal_handlers() -> None:
    import threading

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, _on_signal)


def _interrupted(signum: int) -> int:
    from .io.atomic import remove_temporaries

    remove_temporaries()
    _end_progress_line()
    name = signal.Signals(signum).name
    print(f"mitsuface: stopped by {name}; temporary files removed, no partial result left", file=sys.stderr)
    return 128 + signum


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0] if text else type(e).__name__


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning as one line on stderr (``mitsuface: warning: ...``), not Python's two lines
    with the source line (issue 29: ``register`` printed its scan warnings that way)."""
    _end_progress_line()
    print(f"mitsuface: warning: {str(message).strip().splitlines()[0] if str(message).strip() else category.__name__}",
          file=sys.stderr if file is None else file)


def main(argv=None) -> int:
    import warnings

    from .checks import ArgumentError
    from .io.errors import InputFileError
    from .validate import validate

    _install_signal_handlers()
    warnings.showwarning = _show_warning
    try:
        args = _parser().parse_args(argv)
    except KeyboardInterrupt as e:
        return _interrupted(getattr(e, "signum", signal.SIGINT))
    debug = bool(getattr(args, "debug", False) or os.environ.get("MITSUFACE_DEBUG"))
    if not hasattr(args, "no_limits"):
        args.no_limits = False
    try:
        validate(args)
        return int(args.func(args) or 0)
    except KeyboardInterrupt as e:
        return _interrupted(getattr(e, "signum", signal.SIGINT))
    except BaseException as e:  # noqa: BLE001 -- the one place that turns every failure into a line
        if _SIGNAL_SEEN:  # a signal that surfaced wrapped in another exception (e.g. through Dr.Jit)
            return _interrupted(_SIGNAL_SEEN[-1])
        if isinstance(e, SystemExit):
            raise
        from .render.variant import RenderBackendError

        loop = sys.modules.get(f"{__package__}.fit.loop")  # not imported: not a fit error (and no Dr.Jit)
        FitDivergedError = getattr(loop, "FitDivergedError", ()) if loop else ()

        _end_progress_line()
        if debug:
            import traceback

            traceback.print_exc()
        if isinstance(e, (InputFileError, ArgumentError, RenderBackendError)):
            print(f"mitsuface: error: {e}", file=sys.stderr)
            return 2
        if isinstance(e, ImportError) and "pip install" in str(e):  # an optional extra, found missing late
            print(f"mitsuface: error: {_one_line(e)}", file=sys.stderr)
            return 2
        if FitDivergedError and isinstance(e, FitDivergedError):
            print(f"mitsuface: error: the fit diverged: {e}", file=sys.stderr)
            return 3
        if isinstance(e, OSError) and (e.filename or e.strerror):
            where = f"{e.filename}: " if e.filename else ""
            print(f"mitsuface: error: {where}could not read or write ({e.strerror or _one_line(e)})", file=sys.stderr)
            return 2
        if isinstance(e, (KeyError, ValueError)):
            msg = e.args[0] if isinstance(e, KeyError) and e.args else _one_line(e)
            print(f"mitsuface: error: {msg}", file=sys.stderr)
            return 2
        if isinstance(e, MemoryError):
            print("mitsuface: error: out of memory (try a smaller resolution, fewer samples or views)",
                  file=sys.stderr)
            return 1
        hint = "" if debug else " (rerun with --debug for the traceback)"
        print(f"mitsuface: error: unexpected {type(e).__name__}: {_one_line(e)}{hint}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
