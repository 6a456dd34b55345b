"""Bringing a 3D face scan into the model's correspondence (Blanz & Vetter 1999, §3).

Steps (:func:`register_scan`):

1. **Alignment** from the scan's 3D landmarks to the model's landmark vertices (Umeyama),
   after converting the scan to millimetres when its size says it is in other units.  It
   is rigid by default (``FitSettings.estimate_scale``): a face's size is part of its shape,
   which a model built from registered scans must keep; units are converted separately.
2. **Model fit** to the scan geometry: shape and expression coefficients of the model and
   the similarity, alternating closest-point matching (point-to-plane, with rejection of
   scan-border and far matches) and a linear MAP solve with the model's prior
   (coefficients in standard deviations, so the prior is ``|c|^2``).
3. **Non-rigid refinement** of the fitted template onto the scan, by optimal-step
   non-rigid ICP (:mod:`mitsuface.scans.nicp`, the default) or by the paper's optic flow
   between cylindrical maps (:mod:`mitsuface.scans.flow`).
4. **Texture transfer**: per-vertex colour from the scan's closest surface point, and a
   UV map on the model's layout with a mask of where the scan had no data.

The registered vertices are in correspondence with the model's (vertex i is the same
point of every registered face), so a folder of registered scans can be fed to
:func:`mitsuface.model.build.build_model`; :func:`mitsuface.scans.bootstrap.bootstrap_model`
runs the paper's bootstrapping (register, build, refit, refine, rebuild).
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..io.scan import ScanWarning, detect_units_to_mm, sample_texture
from ..model.morphable import FaceCoefficients, MorphableModel
from ..model.preview import rasterize
from ..model.rigid import Similarity, rodrigues, skew, umeyama
from .flow import FlowSettings, flow_register
from .nicp import NicpSettings, nicp
from ..model.geometry import vertex_normals
from .surface import SurfaceQuery, view_directions, visible_vertices

__all__ = ["FitSettings", "RegistrationSettings", "Registration", "register_scan", "fit_model_to_surface",
           "face_region", "outer_face_region", "surface_distances", "transfer_colors", "uv_texture",
           "METHODS", "REGISTRATION_FORMAT", "REGISTRATION_VERSION"]

REGISTRATION_FORMAT = "mitsuface-registration"
REGISTRATION_VERSION = 1
METHODS = ("nicp", "flow", "none")


@dataclass(frozen=True)
class FitSettings:
    """Model fit to a surface (step 2).  Lengths in mm.

    Attributes:
        iterations: closest-point / solve rounds.
        n_shape: shape components used (None: all).  expressions: fit expressions too.
        sigma_mm: assumed noise of a point-to-plane residual (data weight 1/sigma^2).
        effective_points: the data term is scaled to this many independent observations
            (neighbouring residuals are strongly correlated; without it the prior vanishes).
        landmark_sigma_mm: noise of a 3D landmark.
        max_distance_mm: closest-point matches farther than this are rejected, at the end
            of the schedule (the first rounds accept up to 3x this).
        update_similarity: solve a rigid move of the similarity jointly with the
            coefficients each round.
        estimate_scale: let the similarity scale the model (default: rigid; the scan is
            converted to mm first, and a face's size is shape, which a model built from
            registered scans must keep).
        scan_to_model: also match scan samples to the model surface (both directions;
            model -> scan alone is biased where the scan cannot see the model's surface:
            under the chin and nose, inside the eye sockets).
        scan_samples: how many scan vertices (random, fixed seed) the scan -> model term uses.
    """

    iterations: int = 15
    n_shape: int | None = None
    expressions: bool = True
    sigma_mm: float = 1.0
    effective_points: float = 300.0
    landmark_sigma_mm: float = 2.0
    max_distance_mm: float = 4.0
    update_similarity: bool = True
    estimate_scale: bool = False
    scan_to_model: bool = True
    scan_samples: int = 6000
    model_to_scan_weight: float = 0.0


@dataclass(frozen=True)
class RegistrationSettings:
    """All settings of :func:`register_scan`.

    Attributes:
        method: ``"nicp"`` (default), ``"flow"`` (optic flow on cylindrical maps) or
            ``"none"`` (the model fit only).
        fit, nicp: settings of steps 2 and 3.
        flow: settings of the optic-flow route (``None``: its defaults).
        texture_size: side of the UV texture map in pixels (0: no UV map).
        color_max_distance_mm: a registered vertex further than this from the scan gets no
            colour (the no-data mask).
    """

    method: str = "nicp"
    fit: FitSettings = FitSettings()
    nicp: NicpSettings = NicpSettings()
    flow: object | None = None
    texture_size: int = 1024
    color_max_distance_mm: float = 3.0

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"registration method must be one of {METHODS}, got {self.method!r}")


@dataclass(frozen=True, eq=False)
class Registration:
    """A scan registered to a model.

    Attributes:
        vertices: (n, 3) float64 registered vertices, model frame, mm (in the model's
            correspondence: n = model.n_vertices).
        to_scan: similarity from the model frame (mm) to the scan's coordinates.
        coefficients: the model fit of step 2 (shape, expression; colour projected from
            the transferred colours when the model has a colour model).
        fitted: (n, 3) the model fit's vertices (step 2), model frame.
        colors: (n, 3) float32 linear RGB transferred from the scan (0 where no data).
        color_valid: (n,) bool: the scan had data at the vertex.
        texture, texture_mask: (S, S, 3) float32 UV map on the model's layout and (S, S)
            bool mask of texels with scan data; None when no UV map was made.
        residual_mm: (n,) distance from each registered vertex to the scan (NaN where the
            closest scan point is on the scan's border, i.e. no data).
        units_to_mm: factor from the scan's units to mm.
        metrics: JSON-friendly figures (distances, landmark error, times).
    """

    vertices: np.ndarray
    to_scan: Similarity
    coefficients: FaceCoefficients
    fitted: np.ndarray
    colors: np.ndarray
    color_valid: np.ndarray
    texture: np.ndarray | None
    texture_mask: np.ndarray | None
    residual_mm: np.ndarray
    units_to_mm: float
    metrics: dict = field(default_factory=dict)

    def vertices_in_scan(self) -> np.ndarray:
        """(n, 3) registered vertices in the scan's own coordinates and units."""
        return self.to_scan.apply(self.vertices)


# ---------------------------------------------------------------- regions and distances
def face_region(model: MorphableModel) -> np.ndarray:
    """(n,) bool: the model's face region (forehead to chin, no ears or neck).

    The model's ``metadata["regions"]["narrow_face"]["first_vertices"]`` when it has one
    (the default ICT model: 6,694 vertices), otherwise every vertex.
    """
    n = model.n_vertices
    try:
        k = int(model.metadata["regions"]["narrow_face"]["first_vertices"])
    except (KeyError, TypeError, ValueError):
        return np.ones(n, bool)
    out = np.zeros(n, bool)
    out[:min(k, n)] = True
    return out


_OUTER_CACHE: dict = {}


def outer_face_region(model: MorphableModel) -> np.ndarray:
    """(n,) bool: the face region's outer surface, the part a face scanner can record.

    :func:`face_region` less the vertices that no view from the front half of the head
    sees on the mean face (:func:`~mitsuface.scans.surface.visible_vertices` from ear to
    ear and 45 degrees up and down): the inner surfaces of the lips, the insides of the
    nostrils and the eye sockets behind the lids.  A scan has no data there, so distances
    from those vertices to the scan measure how deep they lie, not how well they are
    registered.  Cached per model id.
    """
    if model.id in _OUTER_CACHE:
        return _OUTER_CACHE[model.id].copy()
    mean = model.shape.mean.astype(np.float64).reshape(-1, 3)
    outer = face_region(model) & visible_vertices(mean, model.triangles, view_directions(), pixel_mm=1.0,
                                                  tolerance_mm=1.0)
    if model.id:  # a model without an id is not cached (an object id could be reused)
        _OUTER_CACHE[model.id] = outer.copy()
    return outer


def _project_colors(model: MorphableModel, colors, valid) -> np.ndarray:
    """Colour coefficients of the transferred colours (valid vertices only, with the prior)."""
    B = model.color.scaled_basis.astype(np.float64).reshape(model.n_vertices, 3, -1)[valid].reshape(-1, model.color.n_components)
    r = (np.asarray(colors, np.float64)[valid] - model.color.mean.reshape(-1, 3)[valid]).reshape(-1)
    sigma2 = 0.05 ** 2 * max(1.0, B.shape[0] / 3000.0)
    H = B.T @ B / sigma2 + np.eye(B.shape[1])
    return np.linalg.solve(H, B.T @ r / sigma2).astype(np.float32)


def _sub_triangles(triangles, keep) -> np.ndarray:
    T = np.asarray(triangles, np.int64)
    return T[np.all(keep[T], axis=1)]


def surface_distances(registered, triangles, region, scan_vertices, scan_triangles, outer=None) -> dict:
    """Distances between a registered mesh (inside a region) and a scan, both ways, mm.

    * registered -> scan: every region vertex to the scan surface, except those whose
      closest scan point lies on the scan's open border (the scan has no data there).
    * scan -> registered: every scan vertex to the region's surface, except those whose
      closest point lies on the region's border (scan parts outside the face region).

    * registered -> scan on the outer surface (``outer``, optional, e.g.
      :func:`outer_face_region`): the region's vertices a scanner can see.

    Returns:
        dict with ``reg_to_scan`` and ``scan_to_reg`` (each: median, p90, mean, max, count),
        ``reg_to_scan_outer`` when ``outer`` is given, and ``per_vertex`` (n,) registered ->
        scan distances (NaN where excluded).
    """
    R = np.asarray(registered, np.float64)
    region = np.asarray(region, bool)
    sq = SurfaceQuery(scan_vertices, scan_triangles)
    c = sq.query(R)
    per_vertex = np.where(c.on_border, np.nan, c.distance)
    d1 = per_vertex[region & np.isfinite(per_vertex)]
    sub = _sub_triangles(triangles, region)
    rq = SurfaceQuery(R, sub)
    c2 = rq.query(scan_vertices)
    d2 = c2.distance[~c2.on_border]

    def stats(d):
        if d.size == 0:
            return {"median": None, "p90": None, "mean": None, "max": None, "count": 0}
        return {"median": float(np.median(d)), "p90": float(np.percentile(d, 90)), "mean": float(d.mean()),
                "max": float(d.max()), "count": int(d.size)}

    out = {"reg_to_scan": stats(d1), "scan_to_reg": stats(d2), "per_vertex": per_vertex}
    if outer is not None:
        out["reg_to_scan_outer"] = stats(per_vertex[np.asarray(outer, bool) & np.isfinite(per_vertex)])
    return out


# ---------------------------------------------------------------- step 2: the model fit
def _basis(model: MorphableModel, settings: FitSettings):
    """(n, 3, k) displacement basis of [shape | expression] and (k,) prior std."""
    ks = model.shape.n_components if settings.n_shape is None else min(settings.n_shape, model.shape.n_components)
    B = [model.shape.scaled_basis[:, :ks]]
    std = [np.ones(ks)]
    ke = 0
    if settings.expressions and model.expressions is not None:
        ke = model.n_expressions
        B.append(model.expressions.scaled_basis)
        pstd = getattr(model.expressions, "prior_std", 1.0)
        std.append(np.full(ke, float(pstd)))
    Bm = np.hstack(B).astype(np.float64).reshape(model.n_vertices, 3, -1)
    return Bm, np.concatenate(std), ks, ke


def _plane_rows(B, mean, a, n, q, sim: Similarity, nr: int):
    """Point-to-plane rows ``n . (s R (mean + B c) + t - q)`` linear in the coefficients c
    (absolute) and, when ``nr``, in a small rigid move (rotation w, translation d and, for
    ``nr == 7``, a relative scale change) about the current similarity; ``a`` is s R v
    at the current coefficients.  Returns (A (k, c + nr), b (k,)) with ``A x ~ b``."""
    nR = sim.scale * n @ sim.rotation  # (k, 3): s R^T n
    A = np.einsum("kj,kjc->kc", nR, B)
    b = np.einsum("kj,kj->k", n, q - sim.translation) - np.einsum("kj,kj->k", nR, mean)
    if nr:
        cols = [np.cross(a, n), n]  # d/dw of n . (w x a) = (a x n) . w;  d/dd = n
        if nr == 7:
            cols.append(np.einsum("kj,kj->k", n, a)[:, None])
        A = np.hstack([A] + cols)
    return A, b


def _point_rows(B, mean, a, L, sim: Similarity, nr: int):
    """Point-to-point rows (3 per point) ``s R (mean + B c) + t ~ L``, as :func:`_plane_rows`."""
    k = L.shape[0]
    A = sim.scale * np.einsum("ij,ljc->lic", sim.rotation, B)  # (k, 3, c)
    b = L - sim.apply(mean)
    if nr:
        blocks = [A, -skew(a), np.broadcast_to(np.eye(3), (k, 3, 3))]  # w x a = -[a]x w
        if nr == 7:
            blocks.append(a[:, :, None])
        A = np.concatenate(blocks, axis=2)
    return A.reshape(3 * k, -1), b.reshape(-1)


def _moved(sim: Similarity, x) -> Similarity:
    """The similarity after the small rigid move x = (w, d[, scale change]) of :func:`_plane_rows`."""
    scale = sim.scale * (1.0 + float(x[6])) if len(x) == 7 else sim.scale
    return Similarity(scale, rodrigues(x[:3]) @ sim.rotation, sim.translation + np.asarray(x[3:6], np.float64))


def _coefficients(model: MorphableModel, c: np.ndarray, ks: int, ke: int) -> FaceCoefficients:
    """The solve's vector (ks shape then ke expression coefficients) as the model's coefficients."""
    shape = np.zeros(model.shape.n_components, np.float32)
    shape[:ks] = c[:ks]
    expr = np.zeros(model.n_expressions, np.float32)
    if ke:
        expr[:] = c[ks:ks + ke]
    return FaceCoefficients(shape, np.zeros(model.color.n_components, np.float32), expr)


def _used_landmarks(model: MorphableModel, scan_landmarks, use_landmarks):
    """(model landmark vertex ids, the scan's landmarks) of the landmarks used, or (None, None)."""
    if scan_landmarks is None or not model.has_ibug68:
        return None, None
    use = np.ones(68, bool) if use_landmarks is None else np.asarray(use_landmarks, bool)
    return model.ibug68[use], np.asarray(scan_landmarks, np.float64)[use]


def _scan_to_model_rows(Bm, mean, a_all, Vs, tri, samples, sample_normals, dmax: float, sim: Similarity, nr: int):
    """Scan -> model: each scan sample against its closest point on the current model
    surface (no hidden-surface bias: every scan point sees the model).  (A, b, matches) of
    the point-to-plane rows at the matched points, or None without a match."""
    cm = SurfaceQuery(Vs, tri).query(samples)
    okm = (~cm.on_border) & (cm.distance < dmax) & (np.sum(cm.normal * sample_normals, axis=1) > 0.5)
    if not okm.any():
        return None
    tri_m = tri[cm.triangle[okm]]
    w3 = cm.bary[okm]
    Bp = np.einsum("kj,kjdc->kdc", w3, Bm[tri_m])  # (k, 3, c) basis at the matched points
    mp = np.einsum("kj,kjd->kd", w3, mean[tri_m])
    ap = np.einsum("kj,kjd->kd", w3, a_all[tri_m])
    A, b = _plane_rows(Bp, mp, ap, cm.normal[okm], samples[okm], sim, nr)
    return A, b, int(okm.sum())


def fit_model_to_surface(model: MorphableModel, target: SurfaceQuery, similarity: Similarity, *,
                         scan_landmarks=None, settings: FitSettings = FitSettings(), region=None,
                         use_landmarks=None, progress: Callable[[str, float], None] | None = None):
    """Fit shape and expression coefficients and the similarity to a scan surface (step 2).

    The scan surface ``target`` is in the scan's (mm) frame; ``similarity`` maps the model
    frame into it.  Each round matches model vertices to their closest scan points in
    the scan frame, rejects border, far and back-facing matches, and solves

        min_c  sum_i w |n_i . (s R v_i(c) + t - q_i)|^2 / sigma^2 + |L(c) - L_scan|^2 / sigma_L^2
               + |c / std_prior|^2

    for the coefficients c and, jointly (``update_similarity``), a small rigid move of the
    similarity: the point-to-plane residuals linearised in the rotation and translation,
    one Gauss-Newton step per round.  (Re-estimating the similarity by Umeyama from the
    closest-point pairs, as before, let it drift: those pairs are biased along the
    surface, and on synthetic scans of model faces the drift tripled the vertex error.)

    Returns:
        (FaceCoefficients, Similarity, (n, 3) model-frame vertices of the fit).
    """
    s = settings
    Bm, pstd, ks, ke = _basis(model, s)
    mean = model.shape.mean.astype(np.float64).reshape(-1, 3)
    region = np.ones(model.n_vertices, bool) if region is None else np.asarray(region, bool)
    lv, scan_landmarks = _used_landmarks(model, scan_landmarks, use_landmarks)
    c = np.zeros(Bm.shape[2])
    sim = similarity
    tri = model.triangles
    samples = sample_normals = None
    if s.scan_to_model:
        pick = np.random.default_rng(0).choice(target.vertices.shape[0], min(s.scan_samples, target.vertices.shape[0]),
                                               replace=False)
        samples, sample_normals = target.vertices[pick], target.normals[pick]
    nc = Bm.shape[2]
    nr = (7 if s.estimate_scale else 6) if s.update_similarity else 0
    for it in range(s.iterations):
        V = mean + Bm @ c
        Vs = sim.apply(V)
        a_all = Vs - sim.translation  # s R v: the model points about the model origin, scan frame
        N = vertex_normals(Vs, tri)
        frac = it / max(s.iterations - 1, 1)
        dmax = s.max_distance_mm * (3.0 - 2.0 * frac)
        H = np.zeros((nc + nr, nc + nr))
        g = np.zeros(nc + nr)
        H[:nc, :nc] = np.diag(1.0 / pstd ** 2)
        if nr:
            H[nc:, nc:] = np.eye(nr) * 1e-6
        cl = target.query(Vs[region])
        ok = (~cl.on_border) & (cl.distance < dmax) & (np.sum(N[region] * cl.normal, axis=1) > 0.5)
        idx = np.nonzero(region)[0][ok]
        if s.model_to_scan_weight > 0 and idx.size:
            A, b = _plane_rows(Bm[idx], mean[idx], a_all[idx], cl.normal[ok], cl.points[ok], sim, nr)
            wd = s.model_to_scan_weight * (s.effective_points / idx.size) / s.sigma_mm ** 2
            H += wd * A.T @ A
            g += wd * A.T @ b
        if s.scan_to_model:
            rows = _scan_to_model_rows(Bm, mean, a_all, Vs, tri, samples, sample_normals, dmax, sim, nr)
            if rows is not None:
                A, b, k = rows
                w2 = (s.effective_points / k) / s.sigma_mm ** 2
                H += w2 * A.T @ A
                g += w2 * A.T @ b
        if lv is not None:
            L = np.asarray(scan_landmarks, np.float64)
            A, b = _point_rows(Bm[lv], mean[lv], a_all[lv], L, sim, nr)
            wl = 1.0 / s.landmark_sigma_mm ** 2
            H += wl * A.T @ A
            g += wl * A.T @ b
        x = np.linalg.solve(H, g)
        c = x[:nc]
        if nr:
            sim = _moved(sim, x[nc:])
        if progress:
            progress("model fit", (it + 1) / s.iterations)
    return _coefficients(model, c, ks, ke), sim, mean + Bm @ c


# ---------------------------------------------------------------- step 4: colour
def transfer_colors(points_scan, scan, max_distance: float):
    """Colour of the scan at its closest surface points to ``points_scan`` (scan frame).

    Returns:
        ((k, 3) float32 linear RGB, (k,) bool valid: a closest point not on the scan's
        border and nearer than ``max_distance`` in scan units, on a coloured scan).
    """
    P = np.asarray(points_scan, np.float64)
    sq = SurfaceQuery(scan.vertices, scan.triangles)
    c = sq.query(P)
    valid = (~c.on_border) & (c.distance < max_distance)
    if scan.texture is not None and scan.texcoords is not None:
        uvt = scan.texcoords[scan.face_texcoords[c.triangle]]  # (k, 3, 2)
        uv = np.einsum("kj,kjc->kc", c.bary, uvt)
        col = sample_texture(scan.texture, uv)
    elif scan.colors is not None:
        col = np.einsum("kj,kjc->kc", c.bary, scan.colors[scan.triangles[c.triangle]]).astype(np.float32)
    else:
        return np.zeros((P.shape[0], 3), np.float32), np.zeros(P.shape[0], bool)
    col = np.where(valid[:, None], col, 0.0).astype(np.float32)
    return col, valid


def uv_texture(model: MorphableModel, vertices_scan, scan, size: int, max_distance: float):
    """A UV texture map of the scan on the model's UV layout (step 4).

    Each texel inside a UV triangle is mapped to its point on the registered surface
    (``vertices_scan``: registered vertices in the scan frame), then to the scan's
    closest surface point and its colour.

    Returns:
        ((size, size, 3) float32 linear RGB, row 0 at v = 1; (size, size) bool mask of
        texels with scan data), or (None, None) without UVs or colour.
    """
    if model.texcoords is None or not scan.has_color or size <= 0:
        return None, None
    uv = model.texcoords.astype(np.float64)
    xy = np.stack([uv[:, 0] * size, (1.0 - uv[:, 1]) * size], axis=1)
    FT = model.face_texcoords.astype(np.int64)
    tri_id, bary = rasterize(xy, np.zeros(uv.shape[0]), FT, size, size)
    hit = tri_id >= 0
    V = np.asarray(vertices_scan, np.float64)
    corners = V[model.triangles[tri_id[hit]]]  # (h, 3, 3)
    pts = np.einsum("hj,hjc->hc", bary[hit].astype(np.float64), corners)
    col, valid = transfer_colors(pts, scan, max_distance)
    tex = np.zeros((size, size, 3), np.float32)
    mask = np.zeros((size, size), bool)
    ys, xs = np.nonzero(hit)
    tex[ys, xs] = col
    mask[ys, xs] = valid
    return tex, mask


# ---------------------------------------------------------------- the pipeline
def _as_mm(scan, landmarks, units_to_mm: float | None):
    L = np.asarray(landmarks, np.float64)
    f = detect_units_to_mm(L) if units_to_mm is None else float(units_to_mm)
    if f != 1.0 and units_to_mm is None:
        names = {1000.0: "metres", 10.0: "centimetres", 25.4: "inches"}
        warnings.warn(f"{scan.source}: the face measures {np.linalg.norm(L[16] - L[0]):.4g} units across; "
                      f"taking the scan to be in {names.get(f, f'units of {1 / f} mm')} and scaling by {f:g}",
                      ScanWarning, stacklevel=3)
    return f


def register_scan(model: MorphableModel, scan, landmarks, *,
                  settings: RegistrationSettings = RegistrationSettings(), units_to_mm: float | None = None,
                  use_landmarks=None, progress: Callable[[str, float], None] | None = None) -> Registration:
    """Register a scan to a model (steps 1-4 of the module docstring).

    Args:
        model: the morphable model (with the 68 iBUG landmark vertices).
        scan: a :class:`mitsuface.io.scan.Scan`.
        landmarks: (68, 3) the scan's iBUG landmarks, scan coordinates.
        units_to_mm: the scan's unit in mm; ``None`` detects it from the face's size
            (warning when it is not 1).
        use_landmarks: optional (68,) bool: which landmarks constrain the registration
            (e.g. not the jaw of detected landmarks, which lie on a silhouette); all are
            still reported.
        progress: optional ``progress(stage, fraction_done)``.
    Returns:
        A :class:`Registration`.
    """
    if not model.has_ibug68:
        raise ValueError("registration needs a model with the 68 iBUG landmark vertices")
    times = {}
    t0 = time.perf_counter()
    f = _as_mm(scan, landmarks, units_to_mm)
    to_mm = Similarity(f)
    scan_mm = scan.transformed(to_mm)
    L = np.asarray(landmarks, np.float64) * f
    mean = model.shape.mean.astype(np.float64).reshape(-1, 3)
    lv_all = model.ibug68
    use = np.ones(68, bool) if use_landmarks is None else np.asarray(use_landmarks, bool)
    lv = lv_all[use]
    sim0 = umeyama(mean[lv], L[use], with_scale=settings.fit.estimate_scale)
    target = SurfaceQuery(scan_mm.vertices, scan_mm.triangles)
    region = face_region(model)
    times["similarity_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    coeffs, sim, fitted = fit_model_to_surface(model, target, sim0, scan_landmarks=L, settings=settings.fit,
                                               region=region, use_landmarks=use, progress=progress)
    times["model_fit_s"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    fitted_s = sim.apply(fitted)  # scan frame, mm
    if settings.method == "nicp":
        reg_s = nicp(fitted_s, model.triangles, target, settings=settings.nicp, landmark_vertices=lv,
                     landmark_targets=L[use], progress=progress)
    elif settings.method == "flow":
        reg_s = flow_register(fitted_s, model.triangles, scan_mm, sim, settings=settings.flow or FlowSettings(),
                              region=region, progress=progress)
    else:
        reg_s = fitted_s
    times["refine_s"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    inv = sim.inverse()
    vertices = inv.apply(reg_s)
    colors, valid = transfer_colors(reg_s, scan_mm, settings.color_max_distance_mm)
    to_scan = to_mm.inverse().compose(sim)  # model frame -> scan units
    reg_units = to_scan.apply(vertices)
    tex, mask = uv_texture(model, reg_units, scan, settings.texture_size, settings.color_max_distance_mm / f)
    if model.color.n_components and np.any(valid):
        coeffs = coeffs.replace(color=_project_colors(model, colors, valid))
    times["texture_s"] = time.perf_counter() - t3
    outer = outer_face_region(model)
    dist = surface_distances(reg_s, model.triangles, region, scan_mm.vertices, scan_mm.triangles, outer)
    dfit = surface_distances(fitted_s, model.triangles, region, scan_mm.vertices, scan_mm.triangles, outer)
    times["total_s"] = time.perf_counter() - t0
    lm = {"registered": reg_s[lv_all], "model_fit": fitted_s[lv_all], "mean_face": sim0.apply(mean[lv_all])}
    metrics = _metrics(settings.method, f, sim, region, outer, use, dist, dfit, lm, L, valid, mask, times)
    return Registration(vertices, to_scan, coeffs, fitted, colors, valid, tex, mask, dist["per_vertex"], f,
                        metrics)


def _metrics(method: str, f: float, sim: Similarity, region, outer, use, dist: dict, dfit: dict, lm: dict, L,
             valid, mask, times: dict) -> dict:
    """A registration's figures (``registration.json``'s ``metrics``)."""
    lm_err, lm_fit, lm_init = (np.linalg.norm(lm[k] - L, axis=1) for k in ("registered", "model_fit", "mean_face"))
    keys = ("reg_to_scan", "reg_to_scan_outer", "scan_to_reg")
    return {
        "method": method,
        "units_to_mm": f,
        "scale_model_to_scan_mm": sim.scale,
        "face_region_vertices": int(region.sum()),
        "outer_face_region_vertices": int(outer.sum()),
        "landmarks_used": int(use.sum()),
        "registered": {k: dist[k] for k in keys},
        "model_fit": {k: dfit[k] for k in keys},
        "landmark_error_mm": {"registered_mean": float(lm_err.mean()), "registered_median": float(np.median(lm_err)),
                              "model_fit_mean": float(lm_fit.mean()), "mean_face_similarity_mean": float(lm_init.mean()),
                              "registered_inner_mean": float(lm_err[17:].mean()),
                              "registered_jaw_mean": float(lm_err[:17].mean())},
        "colour_coverage": float(valid[region].mean()),
        "texture_coverage": None if mask is None else float(mask.mean()),
        "times_s": {k: round(v, 3) for k, v in times.items()},
    }


# ---------------------------------------------------------------- bootstrapping


