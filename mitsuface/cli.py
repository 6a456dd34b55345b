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

import numpy as np

__all__ = ["main"]


# ----------------------------------------------------------------- helpers
def _model(path):
    from .data import load_default_model
    from .io.formats import load_any_model

    return load_default_model() if path in (None, "default") else load_any_model(path)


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


def _write_faces(model, named_faces, out: Path, fmt: str, sheet: bool) -> None:
    """Write each (name, coefficients) as a mesh + JSON, and optionally a contact sheet."""
    out.mkdir(parents=True, exist_ok=True)
    for name, c in named_faces:
        print(_save_face(model, c, out, name, fmt))
    if sheet:
        print(_sheet(model, [c for _, c in named_faces], out))


def _load_coefficients(model, path):
    from .checks import load_params

    return load_params(path, model)


def _sheet(model, coeffs, out: Path, name="sheet.png") -> Path:
    """A PNG contact sheet (numpy preview renderer: needs no Mitsuba)."""
    from .io.image import write_png
    from .model.preview import contact_sheet

    return write_png(out / name, contact_sheet(model, coeffs, size=256))


# ----------------------------------------------------------------- commands
def cmd_info(args) -> int:
    m = _model(args.model)
    print(json.dumps(m.describe(), indent=1))
    return 0


def cmd_sample(args) -> int:
    from .model.synthesis import at_distance, average_face, random_face

    m = _model(args.model)
    rng = np.random.default_rng(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    faces = []
    for i in range(args.n):
        c = average_face(m) if args.average else random_face(m, rng, scale=args.scale,
                                                             expression_scale=args.expression_scale)
        if args.distance is not None and not args.average:
            c = at_distance(c, args.distance)
        faces.append(c)
        path = _save_face(m, c, out, f"face_{i:03d}", args.format)
        print(f"{path}  Mahalanobis {m.mahalanobis(c):.2f}  log-prior {m.log_prior(c):.1f}")
    if args.sheet:
        print(_sheet(m, faces, out))
    return 0


def cmd_morph(args) -> int:
    from .model.synthesis import morph

    m = _model(args.model)
    a = _load_coefficients(m, args.a).coefficients
    b = _load_coefficients(m, args.b).coefficients
    faces = [(f"morph_{i:03d}", morph(a, b, float(t))) for i, t in enumerate(np.linspace(0.0, 1.0, args.steps))]
    _write_faces(m, faces, Path(args.out), args.format, args.sheet)
    return 0


def cmd_caricature(args) -> int:
    from .model.synthesis import caricature

    m = _model(args.model)
    c = _load_coefficients(m, args.face).coefficients
    faces = [(f"caricature_{f:+.2f}", caricature(c, f)) for f in args.factor]
    _write_faces(m, faces, Path(args.out), args.format, args.sheet)
    return 0


def _named_values(specs, flag: str) -> dict[str, float]:
    out = {}
    for spec in specs or []:
        name, eq, s = spec.partition("=")
        try:
            out[name.strip()] = float(s) if eq else 1.0
        except ValueError:
            raise ValueError(f"{flag} {spec!r}: expected NAME=NUMBER") from None
    return out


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
    from .checks import check_input_file

    check_input_file("face", args.face_or_fit, "a render-parameter JSON file or a fit folder")
    if not args.attribute:
        raise ValueError("edit FACE.json needs at least one --attribute NAME=STRENGTH")
    if args.expression:
        raise ValueError("--expression needs the FITDIR form (edit FITDIR --expression smile=0.8)")
    p = _load_coefficients(m, args.face_or_fit)
    c = p.coefficients
    for spec in args.attribute:
        name, _, s = spec.partition("=")
        strength = float(s) if s else 1.0  # checked by validate()
        c = apply_attribute(m, c, name, strength, keep_others=not args.no_keep_others)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(_save_face(m, c, out, args.name, args.format))
    p.replace(coefficients=c, model_id=m.id).save(out / f"{args.name}.json")
    return 0


def cmd_texture(args) -> int:
    _variant(args)
    from .texture.extract import ExtractionSettings
    from .results.write import redo_fit_texture

    m = _model(args.model)
    s = ExtractionSettings(resolution=args.texture_size, symmetric_fill=args.symmetric, ambient_spp=args.ambient_spp)
    for f in redo_fit_texture(m, args.fit_dir, settings=s, image=args.image, refine=args.refine).values():
        print(f)
    return 0


def _reconstruction_spp(args) -> int:
    """``--spp`` of ``relight`` and ``edit FITDIR``, or their default (``results.relight.RECONSTRUCTION_SPP``)."""
    from .results.relight import RECONSTRUCTION_SPP

    return RECONSTRUCTION_SPP if args.spp is None else args.spp


def cmd_relight(args) -> int:
    _variant(args)
    from .render.relight import Light
    from .results.relight import parse_pose, relight_fit
    from .results.folder import read_fit_folder

    m = _model(args.model)
    if args.env is not None and not Path(args.env).is_file():
        from .io.errors import InputFileError

        raise InputFileError(args.env, "an environment map (EXR)", "no such file")
    fd = read_fit_folder(args.fit_dir, m)
    lights = [Light.parse(s) for s in args.light] if args.light else None
    poses = [parse_pose(s) for s in args.pose or []]
    for f in relight_fit(m, fd, args.out, lights=lights, envmap=args.env, scene=args.scene, poses=poses,
                         turntable=args.turntable, spp=_reconstruction_spp(args)).values():
        print(f)
    return 0


def cmd_register(args) -> int:
    from .scans.register import RegistrationSettings
    from .scans.outputs import register_file

    def progress(stage, frac):
        print(f"\r{stage:>10s} {'#' * int(frac * 30):<30s} {frac * 100:5.1f}%", end="", file=sys.stderr)

    settings = RegistrationSettings(method=args.method, texture_size=args.texture_size)
    reg, files = register_file(args.scan, args.landmarks, Path(args.out), _model(args.model), settings=settings,
                               progress=None if args.quiet else progress)
    print(file=sys.stderr)
    for name in sorted(files):
        print(files[name])
    print(json.dumps(reg.metrics, indent=1))
    return 0


def cmd_build_model(args) -> int:
    from .io.model_file import save_model
    from .model.build import build_model

    def progress(stage, frac):
        print(f"\r{stage:>8s} {'#' * int(frac * 30):<30s} {frac * 100:5.1f}%", end="", file=sys.stderr)

    if args.register:
        from .scans.bootstrap import build_model_from_scans

        m, report = build_model_from_scans(args.folder, _model(args.model), rounds=args.rounds,
                                           n_components=args.components, variance_fraction=args.variance,
                                           method=args.method, progress=progress,
                                           metadata={"name": args.name, "units": args.units})
        print(file=sys.stderr)
        for line in report:
            print(line, file=sys.stderr)
        print(save_model(m, args.out))
        print(json.dumps(m.describe(), indent=1))
        return 0
    from .io.exemplars import load_exemplars

    m = build_model(load_exemplars(args.folder, progress=progress), n_components=args.components,
                    variance_fraction=args.variance, progress=progress,
                    metadata={"name": args.name, "units": args.units, "provenance": f"built from {args.folder}"})
    print(file=sys.stderr)
    print(save_model(m, args.out))
    print(json.dumps(m.describe(), indent=1))
    return 0


def cmd_convert_model(args) -> int:
    from .io.model_file import save_model

    m = _model(args.input)
    print(save_model(m, args.output, basis_dtype=np.float16 if args.float16 else np.float32))
    return 0


def cmd_render(args) -> int:
    m = _model(args.model)
    src = Path(args.params)
    face = _load_coefficients(m, src) if src.suffix.lower() == ".json" else src
    _variant(args)
    from .render.scene_file import render_in_scene

    images = render_in_scene(m, face, args.scene, spp=args.spp, width=args.width, height=args.height,
                             turntable=args.turntable)
    from .io.image import write_exr, write_png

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
        cols = min(len(images), 6)
        rows = (len(images) + cols - 1) // cols
        h, w = images[0].shape[:2]
        sheet = np.zeros((rows * h, cols * w, 3), np.float32)
        for i, img in enumerate(images):
            sheet[(i // cols) * h:(i // cols + 1) * h, (i % cols) * w:(i % cols + 1) * w] = img
        print(write_png(out / "turntable.png", sheet))
    return 0


_OPEN_LINE = [False]
"""Whether the progress bar left a line on stderr without its newline."""


def _end_progress_line() -> None:
    if _OPEN_LINE[0]:
        print(file=sys.stderr)
        _OPEN_LINE[0] = False


def _progress_printer():
    state = {"stage": None, "t": time.perf_counter()}

    def cb(ev):
        if ev.stage != state["stage"]:
            if state["stage"] is not None:
                print(file=sys.stderr)
            state["stage"] = ev.stage
        n = ev.iteration + 1
        bar = "#" * int(30 * n / max(ev.iterations, 1))
        print(f"\r{ev.stage:>9s} [{bar:<30s}] {n:4d}/{ev.iterations}  E={ev.energy:10.2f}  {ev.elapsed_s:6.1f}s",
              end="", file=sys.stderr)
        _OPEN_LINE[0] = True
        if n == ev.iterations:
            print(file=sys.stderr)
            _OPEN_LINE[0] = False
            state["stage"] = None

    return cb


def _run_fit(args, images, landmarks, out) -> int:
    from .results.run import FitOptions, fit_and_write, fit_schedule, load_photos
    from .checks import check_fit_inputs

    # every input is read and checked before the variant is chosen and the fit starts
    options = FitOptions.from_args(args)
    lms = check_fit_inputs(images, landmarks, no_limits=args.no_limits, detector=options.detector)
    schedule = fit_schedule(options)
    photos = load_photos(images, lms, options)
    m = _model(args.model)
    _variant(args)
    files, summary = fit_and_write(m, photos, images, out, options, schedule,
                                   callback=None if args.quiet else _progress_printer())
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
    """Exit status 0 when every job is done (or was complete already), 1 when some failed."""
    from .results.run import FitOptions
    from .batch.manifest import read_manifest
    from .batch.coordinator import fit_batch
    from .checks import check_int, check_output_folder, require_extra

    check_output_folder("--out", args.out)
    if args.scheduler:
        require_extra("--scheduler", "a Dask cluster", "dask", ("distributed",))
    check_int("--workers", args.workers, 1, soft_max=256, no_limits=args.no_limits)
    check_int("--retries", args.retries, 0, 100)
    jobs = read_manifest(args.manifest, landmarks=args.landmarks)
    res = fit_batch(jobs, args.out, options=FitOptions.from_args(args), executor=args.scheduler,
                    workers=args.workers, retries=args.retries, progress=not args.quiet)
    for name in sorted(res.files):
        print(res.files[name])
    print(json.dumps({"counts": res.counts, "wall_s": res.wall_s, "failed": res.failed}))
    return 1 if res.failed else 0


# ----------------------------------------------------------------- parser
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mitsuface", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)

    def model_arg(p):
        p.add_argument("--model", default=None, help="model file (.npz, BFM .mat/.h5, eos .bin); default: shipped")

    def fmt_arg(p):
        p.add_argument("--format", choices=("ply", "obj", "glb"), default="ply", help="mesh format")
        p.add_argument("--sheet", action="store_true", help="also write a PNG contact sheet")

    p = sub.add_parser("info", help="what a model file holds")
    p.add_argument("model", nargs="?", default=None)
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("sample", help="random faces from the model's prior")
    model_arg(p)
    fmt_arg(p)
    p.add_argument("-n", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scale", type=float, default=1.0, help="std of the coefficients (1 = the prior)")
    p.add_argument("--distance", type=float, default=None, help="put each face at this Mahalanobis distance")
    p.add_argument("--expression-scale", type=float, default=0.0)
    p.add_argument("--average", action="store_true", help="write the average face")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_sample)

    p = sub.add_parser("morph", help="morph between two faces (coefficient JSON files)")
    model_arg(p)
    fmt_arg(p)
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_morph)

    p = sub.add_parser("caricature", help="caricatures (factor > 1) and anti-faces (factor -1)")
    model_arg(p)
    fmt_arg(p)
    p.add_argument("face")
    p.add_argument("--factor", type=float, nargs="+", default=[-1.0, 0.5, 1.5, 2.0])
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_caricature)

    p = sub.add_parser("edit", help="apply attributes: --attribute fullness=2 --attribute smile=1 "
                       "(to a coefficient JSON, or to a fit folder: rendered into the photo)")
    model_arg(p)
    p.add_argument("face_or_fit", metavar="FACE_OR_FITDIR",
                   help="coefficient JSON, or a folder written by `mitsuface fit` (textured, into the photo)")
    p.add_argument("--attribute", action="append", default=None)
    p.add_argument("--expression", action="append", default=None,
                   help="FITDIR form: BLENDSHAPE=W (e.g. jawOpen=0.5, mouthSmile=0.8) or smile/frown/mouth_open")
    p.add_argument("--no-keep-others", action="store_true")
    p.add_argument("--format", choices=("ply", "obj", "glb"), default="ply")
    p.add_argument("--name", default="edited")
    p.add_argument("--sheet", action="store_true", help="FITDIR form: the paper's edit sequence as one picture")
    p.add_argument("--spp", type=int, default=None,
                   help="FITDIR form: samples per pixel (default 128; the coefficient form does not render)")
    p.add_argument("--variant", default="auto")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_edit)

    p = sub.add_parser("texture", help="extract the illumination-corrected texture of an earlier fit again")
    model_arg(p)
    p.add_argument("fit_dir", metavar="FITDIR")
    p.add_argument("--texture-size", type=int, default=1024, help="texture side (texels)")
    p.add_argument("--symmetric", action="store_true", help="fill unseen texels from their mirror image first")
    p.add_argument("--ambient-spp", type=int, default=32)
    p.add_argument("--image", default=None, help="the fitted photo, if not where summary.json says")
    p.add_argument("--refine", type=int, default=0, metavar="N",
                   help="N steps of differentiable refinement of the texture against the photos (default 0)")
    p.add_argument("--variant", default="auto")
    p.set_defaults(func=cmd_texture)

    p = sub.add_parser("relight", help="relight / re-pose a fit's textured reconstruction (path traced)")
    model_arg(p)
    p.add_argument("fit_dir", metavar="FITDIR")
    p.add_argument("--out", required=True)
    p.add_argument("--scene", default=None, help="a Mitsuba scene file with the $face hook (scenes/*.xml)")
    p.add_argument("--env", default=None, help="a lat-long environment map (EXR)")
    p.add_argument("--light", action="append", default=None, help="AZ,EL[,R,G,B] in degrees (repeatable; write --light=-40,10 for a negative azimuth)")
    p.add_argument("--pose", action="append", default=None, help="yaw=DEG,pitch=DEG[,roll=DEG] (repeatable)")
    p.add_argument("--turntable", type=int, default=0)
    p.add_argument("--spp", type=int, default=None, help="samples per pixel (default 128)")
    p.add_argument("--variant", default="auto")
    p.set_defaults(func=cmd_relight)

    p = sub.add_parser("build-model", help="PCA model from a folder of meshes or cylindrical scans")
    p.add_argument("folder")
    p.add_argument("--out", required=True)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--components", type=int, default=None)
    g.add_argument("--variance", type=float, default=None, help="variance fraction to keep, e.g. 0.98")
    p.add_argument("--name", default="custom")
    p.add_argument("--units", default="mm")
    p.add_argument("--register", action="store_true",
                   help="the folder holds raw scans (+ SCAN.ljson/.txt landmarks): register them first")
    p.add_argument("--rounds", type=int, default=1, help="with --register: bootstrapping rounds")
    p.add_argument("--method", choices=("nicp", "flow", "none"), default="nicp", help="with --register")
    model_arg(p)
    p.set_defaults(func=cmd_build_model)

    p = sub.add_parser("register", help="bring a 3D scan into the model's correspondence")
    model_arg(p)
    p.add_argument("scan", help="scan mesh (.obj with .mtl/texture, .ply with colours, .glb)")
    p.add_argument("--landmarks", required=True, help="68 3D landmarks (.ljson or x y z text), or 'auto'")
    p.add_argument("--method", choices=("nicp", "flow", "none"), default="nicp",
                   help="non-rigid refinement: optimal-step NICP (default), optic flow on cylindrical maps, none")
    p.add_argument("--texture-size", type=int, default=1024, help="UV texture map side in pixels (0: none)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_register)

    p = sub.add_parser("convert-model", help="convert BFM/eos/mitsuface models to the mitsuface format")
    p.add_argument("input")
    p.add_argument("output")
    p.add_argument("--float16", action="store_true")
    p.set_defaults(func=cmd_convert_model)

    p = sub.add_parser("render", help="render a face into a Mitsuba scene file")
    model_arg(p)
    p.add_argument("params", help="render-parameter/coefficient JSON, or a mesh (.ply)")
    p.add_argument("--scene", required=True)
    p.add_argument("--out", required=True, help=".exr/.png, or a folder with --turntable")
    p.add_argument("--spp", type=int, default=64)
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--turntable", type=int, default=0, help="render N views around the face")
    p.add_argument("--variant", default="auto")
    p.add_argument("--deterministic", action="store_true",
                   help="bitwise-reproducible output: Dr.Jit on one thread (slower)")
    p.set_defaults(func=cmd_render)

    def fit_args(p):
        model_arg(p)
        p.add_argument("--renderer", choices=("pbr", "phong"), default="pbr")
        p.add_argument("--schedule", default=None, help="schedule TOML file")
        p.add_argument("--resolution", type=int, default=256, help="final fitting resolution (px)")
        p.add_argument("--iterations-scale", type=float, default=1.0)
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--spp", type=int, default=32, help="samples per pixel of the output renders")
        p.add_argument("--variant", default="auto")
        p.add_argument("--deterministic", action="store_true",
                       help="bitwise-identical results for a seed: Dr.Jit on one thread (slower, see README)")
        p.add_argument("--quiet", action="store_true")
        p.add_argument("--out", required=True)

    p = sub.add_parser("fit", help="fit the model to one or more photos of one person")
    p.add_argument("images", nargs="+")
    p.add_argument("--landmarks", nargs="+", default=None, help=".pts per image, or 'auto' (detected)")
    p.add_argument("--detector", choices=("auto", "mediapipe", "dlib"), default="auto",
                   help="landmark detector for --landmarks auto (auto: MediaPipe, else the dlib extra)")
    p.add_argument("--allow-grey", action="store_true", help="accept grey photos (colour contrast starts at 0)")
    fit_args(p)
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("demo", help="fit the default model to the bundled portrait")
    fit_args(p)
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
    p.add_argument("--detector", choices=("auto", "mediapipe", "dlib"), default="auto",
                   help="landmark detector for --landmarks auto")
    p.add_argument("--allow-grey", action="store_true", help="accept grey photos (colour contrast starts at 0)")
    fit_args(p)
    p.set_defaults(func=cmd_fit_batch)
    _add_common_flags(ap, sub)
    return ap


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


def main(argv=None) -> int:
    from .io.errors import InputFileError
    from .checks import ArgumentError
    from .validate import validate

    _install_signal_handlers()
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
