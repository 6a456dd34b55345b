#!/usr/bin/env python
"""Build mitsuface's default model, ``mitsuface/data/ict_face_model.npz``.

Source: ICT-FaceKit Light (USC Institute for Creative Technologies, MIT licence), as
``../shared/data/ict_facekit/ict_head.npz`` (see ../shared/data/README.md).

Region.  ICT's *full face* area (the first 9,409 vertices / 9,230 quads) covers the face,
the ears, the front of the scalp and the front of the neck down to the collar bones (it
holds no eyeballs, teeth or mouth interior: those are separate ICT meshes, not in the
npz).  The ears and forehead are kept — they make a head that looks like a head and help
pose — but the neck is cut 20 mm below the chin (landmark 8) by a horizontal plane: a
long neck is mostly hidden by collars in photographs and pulls a fit towards clothing.
The cut is a real clip (new vertices on the cut edges, interpolated linearly in every
mode, so the model stays exactly linear), which leaves a clean boundary instead of the
saw-tooth of dropping whole quads.  Vertex order is ICT's (the kept vertices in their
order, then the cut vertices), so the first ``metadata["regions"]["narrow_face"]``
vertices are ICT's narrow face area (forehead to chin, no ears; less the 12 of its vertices
under the cut), useful as a fitting mask.

Identity.  Each ICT identity mode is ``neutral + D_i`` with ICT's identity weights
``w ~ N(0, I)``; restricted to the region the D_i (rows of D, (100, 3n)) are no longer
orthogonal.  The distribution of ``neutral + D^T w`` has covariance ``D^T D``
(no 1/(m-1): these are modes, not samples), so the SVD ``D = U Σ V^T`` gives the
orthonormal basis V with standard deviations Σ, and ``c = U^T w ~ N(0, I)`` again.  The
fewest components reaching 99 % of the variance (at most 60) are kept.

Expressions: ICT's 53 ARKit-style blendshapes (prior std 0.5).  Landmarks: the 68
iBUG/Multi-PIE points.  UVs per polygon corner.  Segments: eyes (with brows), nose,
mouth, rest with smooth transitions.  Colour: the synthetic biophysical albedo model of
:mod:`mitsuface.model.albedo`.  Attributes: fullness and face length learned from the
model's own prior (:mod:`mitsuface.model.measure`), smile, frown and mouth open as
blendshape combinations.

Usage::

    .venv/bin/python scripts/build_default_model.py [--source PATH] [--out PATH] [--sheet PNG]
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mitsuface.data import DEFAULT_MODEL_NAME  # noqa: E402
from mitsuface.io.model_file import load_model, save_model  # noqa: E402
from mitsuface.model import IBUG68_NAMES, Blendshapes, MorphableModel, PcaModel, segmentation_from_centres  # noqa: E402
from mitsuface.model.albedo import SkinPopulation, build_color_model  # noqa: E402
from mitsuface.model.measure import (FaceMeasures, attribute_effects, expression_attributes,  # noqa: E402
                                     learn_shape_attributes)
from mitsuface.model.geometry import vertex_normals  # noqa: E402

DEFAULT_SOURCE = ROOT.parent / "shared" / "data" / "ict_facekit" / "ict_head.npz"
LICENCE_SOURCE_NAME = "LICENSE"

# ------------------------------------------------------------------ build settings
SETTINGS = {
    "neck_cut_below_chin_mm": 20.0,   # the horizontal cut plane, below landmark 8
    "cut_snap_mm": 0.75,             # vertices this close to the plane are put on it (no slivers)
    "shape_variance_fraction": 0.99,
    "shape_max_components": 60,
    "expression_prior_std": 0.5,
    "color_exemplars": 600,
    "color_variance_fraction": 0.99,
    "color_min_components": 12,
    "color_max_components": 20,
    "attribute_samples": 4000,  # regression noise ~ sqrt(k_shape / samples): 500 gives ~33 %
    "segment_radius_mm": {"eyes": 10.0, "nose": 7.0, "mouth": 5.0},  # around landmark polylines
    "segment_transition_mm": 8.0,
    "seed": 1999,
}


# ------------------------------------------------------------------------ the crop
def clip_region(vertices: np.ndarray, polygons: np.ndarray, polygon_uv: np.ndarray, uv: np.ndarray,
                plane_y: float, snap_mm: float):
    """Clip quads/triangles to ``y >= plane_y`` and triangulate them.

    Returns:
        ``(vsrc, tris, tsrc, ftc)``: vsrc (n', 3) rows ``(a, b, t)`` — new vertex j is
        ``(1 - t) X[a] + t X[b]`` for any per-vertex quantity X (t = 0 for kept vertices);
        tris (F', 3) int32 over the new vertices; tsrc (T', 3) the same for texcoords;
        ftc (F', 3) int32 texcoord ids per triangle corner.
    """
    V = np.asarray(vertices, np.float64)
    d = V[:, 1] - plane_y
    d[np.abs(d) < snap_mm] = 0.0
    vkey: dict[tuple, int] = {}
    tkey: dict[tuple, int] = {}
    vsrc: list[tuple] = []
    tsrc: list[tuple] = []

    def interner(index: dict[tuple, int], sources: list[tuple]):
        """Id of the point t of the way from a to b (a vertex or a UV), shared when repeated."""
        def intern(a, b, t):
            if t == 0.0 or a == b:
                key = (a, a, 0.0)
            elif a > b:
                key = (b, a, round(1.0 - t, 9))
            else:
                key = (a, b, round(t, 9))
            if key not in index:
                index[key] = len(sources)
                sources.append(key)
            return index[key]
        return intern

    vid = interner(vkey, vsrc)
    tid = interner(tkey, tsrc)

    tris, ftc = [], []
    for poly, puv in zip(polygons, polygon_uv):
        k = 4 if poly[3] >= 0 else 3
        pv, pt = poly[:k], puv[:k]
        dd = d[pv]
        if np.any(dd < 0) and not np.any(dd > 0):  # below the plane or only touching it
            continue
        if np.all(dd >= 0):
            corners = [(vid(v, v, 0.0), tid(u, u, 0.0)) for v, u in zip(pv, pt)]
            if k == 4:
                # split along the shorter diagonal (better-shaped triangles)
                if np.linalg.norm(V[pv[0]] - V[pv[2]]) <= np.linalg.norm(V[pv[1]] - V[pv[3]]):
                    fan = [(0, 1, 2), (0, 2, 3)]
                else:
                    fan = [(0, 1, 3), (1, 2, 3)]
            else:
                fan = [(0, 1, 2)]
        else:  # Sutherland-Hodgman against the half-space d >= 0
            corners = []
            for i in range(k):
                j = (i + 1) % k
                if dd[i] >= 0:
                    corners.append((vid(pv[i], pv[i], 0.0), tid(pt[i], pt[i], 0.0)))
                if (dd[i] > 0 > dd[j]) or (dd[i] < 0 < dd[j]):
                    t = dd[i] / (dd[i] - dd[j])
                    corners.append((vid(pv[i], pv[j], t), tid(pt[i], pt[j], t)))
            if len(corners) < 3:
                continue
            fan = [(0, i, i + 1) for i in range(1, len(corners) - 1)]
        for f in fan:
            tri = [corners[c][0] for c in f]
            if len(set(tri)) < 3:
                continue
            tris.append(tri)
            ftc.append([corners[c][1] for c in f])
    vsrc_a = np.array(vsrc, np.float64)
    tsrc_a = np.array(tsrc, np.float64)
    tris_a = np.array(tris, np.int64)
    ftc_a = np.array(ftc, np.int64)
    # order: kept original vertices in ICT order, then cut vertices; drop unreferenced
    used = np.unique(tris_a)
    kept = vsrc_a[used]
    order = np.lexsort((kept[:, 0], kept[:, 2] > 0))
    new_ids = used[order]
    remap = np.full(len(vsrc), -1, np.int64)
    remap[new_ids] = np.arange(new_ids.size)
    used_t = np.unique(ftc_a)
    remap_t = np.full(len(tsrc), -1, np.int64)
    remap_t[used_t] = np.arange(used_t.size)
    return (vsrc_a[new_ids], remap[tris_a].astype(np.int32), tsrc_a[used_t], remap_t[ftc_a].astype(np.int32))


def resample(src: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply vertex sources ``(a, b, t)`` to per-vertex data X (..., n, c) -> (..., n', c)."""
    a = src[:, 0].astype(np.int64)
    b = src[:, 1].astype(np.int64)
    t = src[:, 2].astype(np.float32)[:, None]
    X = np.asarray(X, np.float32)
    return (1.0 - t) * X[..., a, :] + t * X[..., b, :]


# ------------------------------------------------------------------ model pieces
def identity_pca(displacements: np.ndarray, mean: np.ndarray, fraction: float, max_k: int) -> PcaModel:
    """Re-orthonormalised identity space of the cropped ICT modes (see module docstring)."""
    D = displacements.reshape(displacements.shape[0], -1).astype(np.float64)  # (100, 3n)
    _, s, vt = np.linalg.svd(D, full_matrices=False)
    var = s**2
    total = float(var.sum())
    cum = np.cumsum(var) / total
    k = int(min(np.searchsorted(cum, fraction - 1e-12) + 1, max_k))
    basis = vt[:k].T
    # sign convention as pca_from_data: largest entry of each component positive
    idx = np.argmax(np.abs(basis), axis=0)
    basis *= np.sign(basis[idx, np.arange(k)])[None, :]
    return PcaModel(mean.reshape(-1), basis.astype(np.float32), s[:k].astype(np.float32), total)


def _polyline(points: np.ndarray, closed: bool = False, step_mm: float = 2.0) -> np.ndarray:
    """Points every ``step_mm`` along a polyline through ``points`` (p, 3)."""
    P = np.vstack([points, points[:1]]) if closed else np.asarray(points)
    out = []
    for a, b in zip(P[:-1], P[1:]):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / step_mm)))
        out.append(a + (b - a) * (np.arange(k)[:, None] / k))
    out.append(P[-1:])
    return np.vstack(out)


def segments(mean_vertices: np.ndarray, ibug: np.ndarray):
    """Eyes (with brows), nose, mouth and rest as tubes around landmark polylines."""
    lm = mean_vertices[ibug]
    centres = {
        "eyes": np.vstack([_polyline(lm[36:42], closed=True), _polyline(lm[42:48], closed=True),
                           _polyline(lm[17:22]), _polyline(lm[22:27])]),
        "nose": np.vstack([_polyline(lm[27:31]), _polyline(lm[31:36]),
                           _polyline(lm[[31, 30, 35]])]),
        "mouth": np.vstack([_polyline(lm[48:60], closed=True), _polyline(lm[60:68], closed=True)]),
    }
    return segmentation_from_centres(mean_vertices, centres, radius_mm=SETTINGS["segment_radius_mm"],
                                     transition_mm=SETTINGS["segment_transition_mm"])


def _png(path: Path, image: np.ndarray) -> None:
    from PIL import Image

    from mitsuface.io.image import to_srgb8

    Image.fromarray(to_srgb8(image)).save(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--source", type=Path, default=DEFAULT_SOURCE, help="ICT-FaceKit ict_head.npz")
    ap.add_argument("--out", type=Path, default=ROOT / "mitsuface" / "data" / DEFAULT_MODEL_NAME)
    ap.add_argument("--sheet", type=Path, default=ROOT / "out" / "default_model_sheet.png",
                    help="contact sheet of 8 random faces (PNG); '' to skip")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t0:6.1f}s] {msg}", flush=True)

    if not args.source.is_file():
        print(f"error: {args.source}: expected the ICT-FaceKit npz (see ../shared/data/README.md), "
              "found no such file", file=sys.stderr)
        return 2
    z = np.load(args.source)
    neutral = z["neutral"].astype(np.float32)
    lm_ict = z["landmarks_multipie68"].astype(np.int64)
    n_poly = int(z["full_face_polygons"])
    n_full = int(z["full_face_vertices"])
    n_narrow = int(z["narrow_face_vertices"])
    polygons = z["faces"][:n_poly]
    if polygons.max() >= n_full:
        raise SystemExit(f"{args.source}: the full-face polygons use vertex {polygons.max()} >= {n_full}")
    plane_y = float(neutral[lm_ict[8], 1] - SETTINGS["neck_cut_below_chin_mm"])
    vsrc, tris, tsrc, ftc = clip_region(neutral, polygons, z["face_uv"][:n_poly], z["uv"], plane_y,
                                        SETTINGS["cut_snap_mm"])
    n = vsrc.shape[0]
    n_cut = int(np.sum(vsrc[:, 2] > 0))
    log(f"region: {n} vertices ({n_cut} on the cut), {tris.shape[0]} triangles")

    mean = resample(vsrc, neutral)
    old_to_new = {int(a): i for i, (a, b, t) in enumerate(vsrc) if t == 0}
    ibug = np.array([old_to_new[int(i)] for i in lm_ict], np.int32)
    narrow_prefix = int(np.sum(vsrc[:, 0][vsrc[:, 2] == 0] < n_narrow))
    assert np.all(vsrc[:narrow_prefix, 0] < n_narrow) and np.all(vsrc[:narrow_prefix, 2] == 0)
    texcoords = resample(tsrc, z["uv"][None])[0] if tsrc.size else None
    # winding: normals must point out of the face (+z at the nose tip)
    normals = vertex_normals(mean, tris).astype(np.float32)
    tip = ibug[30]
    if normals[tip, 2] < 0:
        tris = tris[:, ::-1].copy()
        ftc = ftc[:, ::-1].copy()
        normals = -normals
    assert normals[tip, 2] > 0.9, f"nose-tip normal {normals[tip]} does not point out of the face"
    log(f"winding: nose-tip normal {np.round(normals[tip], 3).tolist()}")

    ident = resample(vsrc, z["identity_displacements"])  # (100, n, 3)
    shape = identity_pca(ident, mean, SETTINGS["shape_variance_fraction"], SETTINGS["shape_max_components"])
    log(f"shape: {shape.n_components} components, {shape.variance_fraction():.4f} of the variance, "
        f"top std {np.round(shape.std[:3], 1).tolist()}")
    expr = resample(vsrc, z["expression_displacements"])  # (53, n, 3)
    names = tuple(str(s) for s in z["expression_names"])
    blend = Blendshapes(names, expr.reshape(expr.shape[0], -1).T, SETTINGS["expression_prior_std"])
    seg = segments(mean, ibug)
    rng = np.random.default_rng(SETTINGS["seed"])
    population = SkinPopulation()
    color, color_info = build_color_model(mean, tris, ibug, rng, n_exemplars=SETTINGS["color_exemplars"],
                                          variance_fraction=SETTINGS["color_variance_fraction"],
                                          min_components=SETTINGS["color_min_components"],
                                          max_components=SETTINGS["color_max_components"],
                                          population=population)
    log(f"colour: {color.n_components} components, {color.variance_fraction():.4f} of the variance")

    licence_text = (args.source.parent / LICENCE_SOURCE_NAME).read_text()
    metadata = {
        "name": "ict-face",
        "units": "mm",
        "frame": "x to the subject's left, y up, z out of the face; origin inside the head (ICT)",
        "licence": ("MIT (ICT-FaceKit, Copyright (c) 2020 USC Institute for Creative Technologies); "
                    "see mitsuface/data/LICENSE-ICT-FaceKit.txt. The colour model is synthetic "
                    "(mitsuface, MIT)."),
        "provenance": {
            "source": "ICT-FaceKit Light: ict_head.npz (neutral, 100 identity modes, 53 expressions, "
                      "Multi-PIE 68 landmarks, UVs)",
            "source_file": str(args.source.name),
            "script": "scripts/build_default_model.py",
            "region": (f"ICT full face area (first {n_full} vertices / {n_poly} quads: face, ears, front "
                       f"of scalp and neck) clipped by the plane y = {plane_y:.2f} mm "
                       f"({SETTINGS['neck_cut_below_chin_mm']:g} mm below landmark 8, the chin); "
                       "quads triangulated along the shorter diagonal, normals outwards"),
            "vertices": n, "cut_vertices": n_cut, "triangles": int(tris.shape[0]),
            "shape_components": shape.n_components,
            "shape_variance_kept": round(shape.variance_fraction(), 5),
            "shape_method": ("SVD of the cropped (100, 3n) identity displacements D: basis = right "
                             "singular vectors, std = singular values (covariance D^T D, ICT weights "
                             "~ N(0, I))"),
            "expressions": len(names),
            "color_components": color.n_components,
            "settings": SETTINGS,
            "date": _dt.date.today().isoformat(),
        },
        "regions": {"narrow_face": {"first_vertices": narrow_prefix,
                                    "description": "ICT narrow face area (forehead to chin, no ears, "
                                                   "no neck; less its few vertices under the neck "
                                                   "cut): the first N vertices"}},
        "color_model": color_info,
    }
    model = MorphableModel(shape=shape, color=color, triangles=tris, expressions=blend,
                           texcoords=texcoords, face_texcoords=ftc, landmark_names=IBUG68_NAMES,
                           landmark_vertices=ibug, segments=seg, metadata=metadata)

    arng = np.random.default_rng(SETTINGS["seed"] + 1)
    shape_attrs = learn_shape_attributes(model, arng, SETTINGS["attribute_samples"])
    model = model.with_attributes(*shape_attrs, *expression_attributes(model))
    from mitsuface.model.synthesis import random_face

    check_faces = [model.mean_coefficients()] + [random_face(model, np.random.default_rng(100 + i))
                                                  for i in range(10)]
    effects = attribute_effects(model, 2.0, keep_others=True, faces=check_faces)
    effects_raw = attribute_effects(model, 2.0, keep_others=False, faces=check_faces)
    log("attribute +2 effects (label stds), orthogonalised: "
        + json.dumps({a: {k: round(v, 2) for k, v in e.items()} for a, e in effects.items()}))
    log("attribute +2 effects (label stds), raw:            "
        + json.dumps({a: {k: round(v, 2) for k, v in e.items()} for a, e in effects_raw.items()}))
    model.metadata["attributes"] = {
        a.name: {"description": a.description, "unit": a.unit} for a in model.attributes}
    model.metadata["attribute_check"] = {
        "strength": 2.0, "orthogonalised": effects, "raw": effects_raw,
        "note": "mean change of each label (in label standard deviations under the prior) when "
                "the attribute is applied to the average face and 10 random faces"}
    model.metadata["measures"] = {"cheek_jaw_region_vertices": int(FaceMeasures.for_model(model).region.size)}

    out = save_model(model, args.out, basis_dtype=np.float16)
    size_mb = out.stat().st_size / 2**20
    log(f"wrote {out} ({size_mb:.2f} MiB)")
    lic = out.parent / "LICENSE-ICT-FaceKit.txt"
    lic.write_text(
        "The default model mitsuface/data/ict_face_model.npz is derived from ICT-FaceKit\n"
        "(https://github.com/ICT-VGL/ICT-FaceKit), released under the MIT licence below.\n\n"
        "Derived by scripts/build_default_model.py: the full face area, clipped 20 mm below the\n"
        "chin; quads triangulated; identity modes re-orthonormalised by SVD and truncated to 99 %\n"
        "of the variance; the 53 expression blendshapes, the 68 Multi-PIE landmarks and the UVs\n"
        "restricted to that region; bases stored as float16.  The colour (albedo) model, the\n"
        "segments and the attributes are mitsuface's own (synthetic, see the model metadata).\n\n"
        "-----------------------------------------------------------------------------\n\n"
        + licence_text)
    log(f"wrote {lic}")

    # round trip and a look
    loaded = load_model(out)
    err = np.abs(loaded.shape.basis - model.shape.basis).max()
    log(f"reloaded: id {loaded.id}, max basis difference after float16 {err:.2e}")
    if str(args.sheet):
        from mitsuface.model.preview import contact_sheet

        srng = np.random.default_rng(7)
        faces = [random_face(loaded, srng) for _ in range(8)]
        args.sheet.parent.mkdir(parents=True, exist_ok=True)
        _png(args.sheet, contact_sheet(loaded, faces, size=256))
        log(f"wrote {args.sheet}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
