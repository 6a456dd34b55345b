"""Building a morphable model from a database of exemplar faces (Blanz & Vetter 1999, §3).

The exemplars must already be *in correspondence*: vertex i of every exemplar is the
same point of the face (the paper obtains this by optic-flow registration of the scans
to a reference).  Each exemplar gives a shape vector S_i = (x1, y1, z1, ...) and a
texture vector T_i = (r1, g1, b1, ...) of linear RGB albedo; PCA of the S_i and of the
T_i gives the shape and colour models (paper eqs. 1-2).

Exemplars come from

* meshes in correspondence (``.ply``, ``.obj``, ``.glb``, read with
  :func:`mitsuface.io.mesh.load_mesh`): same vertex count and same triangles in every
  file, per-vertex colours in all of them or in none;
* cylindrical range scans like the paper's Cyberware scans: ``.npz`` files with
  ``radius`` (H, W) mm, ``rgb`` (H, W, 3) linear RGB in [0, 1], ``h`` (H,) mm and ``phi``
  (W,) radians on a regular (h, phi) grid, converted by :func:`cylinder_to_mesh`.  Scans
  are in correspondence when they are sampled on the same grid of a common
  parameterisation (e.g. resampled after registration); their grids must be identical.

Missing scan samples (radius NaN, infinite or <= 0; scanners leave holes at the hair,
the ears and under the chin) are an error by default.  With ``missing="drop"`` they are
removed *consistently*: :func:`load_exemplars` drops every grid point that is missing in
*any* scan, from all scans, together with the triangles touching it, so the exemplars
stay in correspondence.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from .morphable import MorphableModel
from .pca import PcaModel, pca_from_data

__all__ = ["Exemplars", "load_exemplars", "cylinder_to_mesh", "read_cylinder_scan", "build_model",
           "project_exemplars", "EXEMPLAR_SUFFIXES"]

EXEMPLAR_SUFFIXES = (".ply", ".obj", ".glb", ".npz")
_SCAN_KEYS = ("radius", "rgb", "h", "phi")


@dataclass(frozen=True, eq=False)
class Exemplars:
    """m exemplar faces in correspondence.

    Attributes:
        shapes: (m, 3n) float32 shape vectors, model units (mm).
        colors: (m, 3n) float32 linear RGB albedo vectors, or None when the exemplars
            have no colour.
        triangles: (F, 3) int32 shared triangles.
        names: m names (file stems), for reports and attribute labels.
    """

    shapes: np.ndarray
    colors: np.ndarray | None
    triangles: np.ndarray
    names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        S = np.asarray(self.shapes, np.float32)
        if S.ndim != 2 or S.shape[1] % 3:
            raise ValueError(f"Exemplars: shapes must be (m, 3n), got {S.shape}")
        object.__setattr__(self, "shapes", S)
        if self.colors is not None:
            C = np.asarray(self.colors, np.float32)
            if C.shape != S.shape:
                raise ValueError(f"Exemplars: colors must be {S.shape}, got {C.shape}")
            object.__setattr__(self, "colors", C)
        object.__setattr__(self, "triangles", np.asarray(self.triangles, np.int32).reshape(-1, 3))
        names = tuple(self.names) or tuple(f"exemplar{i:04d}" for i in range(S.shape[0]))
        if len(names) != S.shape[0]:
            raise ValueError(f"Exemplars: {len(names)} names for {S.shape[0]} exemplars")
        object.__setattr__(self, "names", names)

    @property
    def n_exemplars(self) -> int:
        return int(self.shapes.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.shapes.shape[1] // 3)

    @staticmethod
    def from_arrays(vertices, triangles, colors=None, names: Sequence[str] = ()) -> "Exemplars":
        """From (m, n, 3) vertex positions and optional (m, n, 3) linear colours."""
        V = np.asarray(vertices, np.float32)
        if V.ndim != 3 or V.shape[2] != 3:
            raise ValueError(f"vertices must be (m, n, 3), got {V.shape}")
        C = None if colors is None else np.asarray(colors, np.float32).reshape(V.shape[0], -1)
        return Exemplars(V.reshape(V.shape[0], -1), C, triangles, tuple(names))


# ---------------------------------------------------------------- cylinder scans
def _grid_triangles(H: int, W: int, wrap: bool, flip: bool) -> np.ndarray:
    """Two triangles per grid cell, vertex id = row * W + column."""
    cols = W if wrap else W - 1
    i, j = np.meshgrid(np.arange(H - 1), np.arange(cols), indexing="ij")
    a = i * W + j
    b = i * W + (j + 1) % W
    c = (i + 1) * W + (j + 1) % W
    d = (i + 1) * W + j
    t = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    if flip:
        t = t[:, [0, 2, 1]]
    return t.astype(np.int32)


@dataclass(frozen=True, eq=False)
class _CylinderMesh:
    vertices: np.ndarray
    colors: np.ndarray
    triangles: np.ndarray
    kept: np.ndarray  # (H*W,) bool: which grid points became vertices


def cylinder_to_mesh(radius, rgb, h, phi, *, missing: str = "error", keep=None):
    """Convert a cylindrical scan (paper §3: r(h, phi), R(h, phi), G, B) to a triangle mesh.

    Grid point (row i, column j) becomes vertex ``i * W + j`` at
    ``x = r sin(phi), y = h, z = r cos(phi)`` (phi = 0 faces +z, the model's front; phi
    grows towards +x, the subject's left; y up).  Each grid cell gives two triangles,
    counter-clockwise seen from outside whatever the directions of ``h`` and ``phi``;
    when ``phi`` covers the full circle the last column is joined to the first.

    Args:
        radius: (H, W) mm; NaN, infinite or <= 0 means no sample.
        rgb: (H, W, 3) linear RGB in [0, 1].
        h: (H,) strictly monotonic heights, mm.  phi: (W,) strictly monotonic angles, rad.
        missing: ``"error"`` (default) raises on missing samples; ``"drop"`` removes them
            and the triangles touching them (vertex ids are renumbered).
        keep: optional (H, W) bool mask of the grid points to keep (all others dropped,
            whatever ``missing`` says); used to drop the same points from every scan.
    Returns:
        A :class:`mitsuface.io.mesh.Mesh` (vertices (n, 3) float32 mm, colours linear).
    Raises:
        ValueError: inconsistent shapes, non-monotonic axes, colours outside [0, 1], or
            missing samples with ``missing="error"``.
    """
    from ..io.mesh import Mesh

    cm = _cylinder(radius, rgb, h, phi, missing=missing, keep=keep)
    return Mesh(cm.vertices, cm.triangles, cm.colors)


def _cylinder(radius, rgb, h, phi, *, missing: str = "error", keep=None) -> _CylinderMesh:
    R = np.asarray(radius, np.float64)
    C = np.asarray(rgb, np.float64)
    hh = np.asarray(h, np.float64).reshape(-1)
    pp = np.asarray(phi, np.float64).reshape(-1)
    if R.ndim != 2:
        raise ValueError(f"radius must be (H, W), got {R.shape}")
    H, W = R.shape
    if H < 2 or W < 2:
        raise ValueError(f"a scan needs at least a 2 x 2 grid, got {R.shape}")
    if C.shape != (H, W, 3):
        raise ValueError(f"rgb must be ({H}, {W}, 3), got {C.shape}")
    if hh.shape != (H,) or pp.shape != (W,):
        raise ValueError(f"h must be ({H},) and phi ({W},), got {hh.shape} and {pp.shape}")
    dh, dp = np.diff(hh), np.diff(pp)
    if not (np.all(dh > 0) or np.all(dh < 0)) or not (np.all(dp > 0) or np.all(dp < 0)):
        raise ValueError("h and phi must be strictly monotonic (a regular scan grid)")
    if missing not in ("error", "drop"):
        raise ValueError(f"missing must be 'error' or 'drop', got {missing!r}")
    valid = np.isfinite(R) & (R > 0)
    valid_c = np.all(np.isfinite(C), axis=2)
    ok = valid & valid_c
    if keep is not None:
        keep = np.asarray(keep, bool)
        if keep.shape != (H, W):
            raise ValueError(f"keep must be ({H}, {W}), got {keep.shape}")
        if np.any(keep & ~ok):
            raise ValueError(f"{int(np.sum(keep & ~ok))} grid points to keep have no sample")
        ok = keep
    elif not np.all(ok):
        if missing == "error":
            raise ValueError(f"{int(np.sum(~ok))} of {H * W} grid points have no sample (radius NaN or "
                             "<= 0, or colour not finite); pass missing='drop' to remove them")
    cv = C[ok]
    if cv.size and (cv.min() < -1e-6 or cv.max() > 1 + 1e-6):
        raise ValueError(f"rgb must be linear RGB in [0, 1], found {cv.min():.3g}..{cv.max():.3g} "
                         "(8-bit values? divide by 255 and decode sRGB first)")
    step = abs(pp[-1] - pp[0]) / (W - 1)
    wrap = abs(abs(pp[-1] - pp[0]) + step - 2 * np.pi) < 0.5 * step
    flip = (dh[0] > 0) != (dp[0] > 0)  # cross(d/dphi, d/dh) points outward when both grow
    P, Hg = np.meshgrid(pp, hh)
    Rz = np.where(ok, R, 0.0)
    V = np.stack([Rz * np.sin(P), Hg, Rz * np.cos(P)], axis=-1).reshape(-1, 3)
    T = _grid_triangles(H, W, wrap, flip)
    flat = ok.reshape(-1)
    if not np.all(flat):
        T = T[np.all(flat[T], axis=1)]
        new_id = np.cumsum(flat) - 1
        T = new_id[T]
        V = V[flat]
    cols = np.clip(C.reshape(-1, 3)[flat], 0.0, 1.0)
    return _CylinderMesh(V.astype(np.float32), cols.astype(np.float32), T.astype(np.int32), flat)


def read_cylinder_scan(path) -> dict[str, np.ndarray]:
    """Read a cylindrical scan ``.npz`` (``radius``, ``rgb``, ``h``, ``phi``)."""
    from ..io.errors import InputFileError

    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "a cylindrical scan .npz", "no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _SCAN_KEYS if k not in z.files]
            if missing:
                raise InputFileError(path, f"a cylindrical scan .npz with {', '.join(_SCAN_KEYS)}",
                                     f"{missing} missing (keys: {', '.join(sorted(z.files)[:8])})")
            return {k: np.asarray(z[k]) for k in _SCAN_KEYS}
    except InputFileError:
        raise
    except (OSError, ValueError) as e:
        raise InputFileError(path, "a cylindrical scan .npz", f"unreadable data ({e})") from None


# ---------------------------------------------------------------- exemplars
def _list_sources(source) -> list[Path]:
    from ..io.errors import InputFileError

    if isinstance(source, (str, Path)):
        p = Path(source)
        if p.is_dir():
            files = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in EXEMPLAR_SUFFIXES
                           and not q.name.startswith("."))
            if not files:
                raise InputFileError(p, f"a folder of exemplar files ({', '.join(EXEMPLAR_SUFFIXES)})",
                                     "none")
            return files
        return [p]
    files = [Path(q) for q in source]
    if not files:
        raise ValueError("no exemplar files given")
    return files


def load_exemplars(source: str | Path | Iterable[str | Path], *, missing: str = "error",
                   progress: Callable[[str, float], None] | None = None) -> Exemplars:
    """Read exemplar faces in correspondence from a folder or a list of files.

    Args:
        source: a folder (every ``.ply/.obj/.glb/.npz`` in it, sorted by name) or files.
        missing: for cylindrical scans: ``"error"`` or ``"drop"`` (see the module
            docstring); the same points are dropped from every scan.
        progress: optional ``progress("reading", fraction_done)``.
    Returns:
        :class:`Exemplars` (colours only when every exemplar has them).
    Raises:
        InputFileError: an unreadable file, or the first file whose vertex count,
            triangles, colours or scan grid differ from the first exemplar's (the message
            gives both counts).
    """
    from ..io.errors import InputFileError
    from ..io.mesh import load_mesh

    files = _list_sources(source)
    report = progress or (lambda stage, frac: None)
    scans = [f for f in files if f.suffix.lower() == ".npz"]
    if scans and len(scans) != len(files):
        raise InputFileError(scans[0], "exemplars of one kind (all meshes or all cylindrical scans)",
                             f"{len(scans)} scans among {len(files)} files")
    m = len(files)
    shapes = colors = None
    ref_tris = None
    ref_name = files[0]
    has_colour = None
    if scans:
        grids = []
        keep = None
        for f in files:
            g = read_cylinder_scan(f)
            grids.append(g)
            R = np.asarray(g["radius"], np.float64)
            C = np.asarray(g["rgb"], np.float64)
            ok = np.isfinite(R) & (R > 0)
            if C.shape == R.shape + (3,):
                ok &= np.all(np.isfinite(C), axis=2)
            if keep is None:
                g0 = g
                keep = ok
            else:
                if R.shape != g0["radius"].shape or not (np.allclose(g["h"], g0["h"]) and
                                                         np.allclose(g["phi"], g0["phi"])):
                    raise InputFileError(f, f"a scan on the grid of {ref_name.name} "
                                         f"({g0['radius'].shape[0]} x {g0['radius'].shape[1]} h, phi samples)",
                                         f"a {R.shape[0]} x {R.shape[1]} grid or other h/phi values")
                keep = keep & ok
            if missing == "error" and not np.all(ok):
                raise InputFileError(f, "a scan without missing samples",
                                     f"{int(np.sum(~ok))} missing (use missing='drop')")
        for i, (f, g) in enumerate(zip(files, grids)):
            try:
                cm = _cylinder(g["radius"], g["rgb"], g["h"], g["phi"], keep=keep)
            except ValueError as e:
                raise InputFileError(f, "a consistent cylindrical scan", str(e)) from None
            if shapes is None:
                shapes = np.empty((m, cm.vertices.size), np.float32)
                colors = np.empty((m, cm.vertices.size), np.float32)
                ref_tris = cm.triangles
            shapes[i] = cm.vertices.reshape(-1)
            colors[i] = cm.colors.reshape(-1)
            report("reading", (i + 1) / m)
        return Exemplars(shapes, colors, ref_tris, tuple(f.stem for f in files))
    for i, f in enumerate(files):
        mesh = load_mesh(f)
        if shapes is None:
            n = mesh.n_vertices
            shapes = np.empty((m, 3 * n), np.float32)
            has_colour = mesh.colors is not None
            colors = np.empty((m, 3 * n), np.float32) if has_colour else None
            ref_tris = mesh.triangles
        else:
            if mesh.n_vertices != n or mesh.triangles.shape != ref_tris.shape:
                raise InputFileError(f, f"{n} vertices and {ref_tris.shape[0]} triangles like {ref_name.name} "
                                     "(exemplars in correspondence)",
                                     f"{mesh.n_vertices} vertices and {mesh.triangles.shape[0]} triangles")
            if not np.array_equal(mesh.triangles, ref_tris):
                bad = int(np.argmax(np.any(mesh.triangles != ref_tris, axis=1)))
                raise InputFileError(f, f"the same triangles as {ref_name.name} (exemplars in correspondence)",
                                     f"triangle {bad} = {mesh.triangles[bad].tolist()} instead of "
                                     f"{ref_tris[bad].tolist()}")
            if (mesh.colors is not None) != has_colour:
                raise InputFileError(f, "vertex colours" if has_colour else "no vertex colours",
                                     f"{'none' if has_colour else 'vertex colours'} "
                                     f"(unlike {ref_name.name}: colour all exemplars or none)")
        shapes[i] = mesh.vertices.reshape(-1)
        if has_colour:
            colors[i] = mesh.colors.reshape(-1)
        report("reading", (i + 1) / m)
    return Exemplars(shapes, colors, ref_tris, tuple(f.stem for f in files))


# ---------------------------------------------------------------- building
def build_model(exemplars: Exemplars | str | Path | Iterable, *, n_components: int | None = None,
                variance_fraction: float | None = None,
                progress: Callable[[str, float], None] | None = None,
                metadata: dict | None = None) -> MorphableModel:
    """PCA shape and colour models of exemplars in correspondence (paper §3, eqs. 1-2).

    Args:
        exemplars: :class:`Exemplars`, or a folder / list of files for :func:`load_exemplars`.
        n_components: components to keep in each model (at most m - 1; the colour model
            keeps at most its own rank).  Default: all.
        variance_fraction: alternatively, the fewest components keeping this fraction
            of each model's variance.
        progress: optional ``progress(stage, fraction_done)``; stages are prefixed with
            ``"shape "`` and ``"color "``.
        metadata: merged over the defaults (name, units mm, provenance).
    Returns:
        A :class:`MorphableModel` with per-vertex linear RGB colour; without colours in
        the exemplars the colour model has zero components and a constant plausible
        skin albedo.  No landmarks, expressions or segments (add them afterwards).
    """
    from ..io.eos import DEFAULT_SKIN_ALBEDO

    if not isinstance(exemplars, Exemplars):
        exemplars = load_exemplars(exemplars, progress=progress)
    report = progress or (lambda stage, frac: None)
    m = exemplars.n_exemplars
    if m < 2:
        raise ValueError(f"building a model needs at least 2 exemplars, got {m}")
    shape = pca_from_data(exemplars.shapes, n_components=n_components, variance_fraction=variance_fraction,
                          progress=lambda s, f: report(f"shape {s}", f))
    dim = exemplars.shapes.shape[1]
    if exemplars.colors is not None:
        color = pca_from_data(exemplars.colors, variance_fraction=variance_fraction,
                              progress=lambda s, f: report(f"color {s}", f))
        if n_components is not None:
            color = color.truncated(n_components)
        color_note = f"PCA of the exemplars' per-vertex linear RGB ({color.n_components} components)"
    else:
        color = PcaModel(np.tile(np.asarray(DEFAULT_SKIN_ALBEDO, np.float32), dim // 3),
                         np.zeros((dim, 0), np.float32), np.zeros(0, np.float32))
        color_note = f"none in the exemplars: constant linear albedo {list(DEFAULT_SKIN_ALBEDO)}"
    meta = {"name": "built-model", "units": "mm",
            "provenance": f"built by mitsuface.model.build from {m} exemplars",
            "color_model": color_note,
            "exemplars": list(exemplars.names[:1000])}
    meta.update(metadata or {})
    return MorphableModel(shape=shape, color=color, triangles=exemplars.triangles, metadata=meta)


def project_exemplars(model: MorphableModel, exemplars: Exemplars) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients of every exemplar in the model (for attributes, paper §3).

    Returns:
        (shape (m, k_s), color (m, k_c)) float32 in standard deviations; the colour
        array is (m, 0) when the exemplars or the model have no colour.  Feed them to
        :func:`mitsuface.model.attributes.attribute_from_labels`.
    """
    if exemplars.n_vertices != model.n_vertices:
        raise ValueError(f"exemplars have {exemplars.n_vertices} vertices, the model {model.n_vertices}")
    S = exemplars.shapes.astype(np.float64) - model.shape.mean
    std = model.shape.std.astype(np.float64)
    cs = (S @ model.shape.basis.astype(np.float64)) / np.where(std > 0, std, 1.0)
    cs[:, std == 0] = 0
    if exemplars.colors is None or model.color.n_components == 0:
        cc = np.zeros((exemplars.n_exemplars, 0))
    else:
        C = exemplars.colors.astype(np.float64) - model.color.mean
        cstd = model.color.std.astype(np.float64)
        cc = (C @ model.color.basis.astype(np.float64)) / np.where(cstd > 0, cstd, 1.0)
        cc[:, cstd == 0] = 0
    return cs.astype(np.float32), cc.astype(np.float32)


# ---------------------------------------------------------------- from raw scans
def _landmark_file(scan: Path) -> Path | None:
    for suffix in (".ljson", ".lm3.txt", ".txt", ".landmarks.txt"):
        for cand in (scan.with_suffix(suffix), scan.parent / (scan.stem + suffix)):
            if cand.is_file():
                return cand
    return None


def build_model_from_scans(folder, reference: MorphableModel, *, rounds: int = 1, n_components: int | None = None,
                           variance_fraction: float | None = None, method: str = "nicp",
                           progress: Callable[[str, float], None] | None = None,
                           metadata: dict | None = None) -> tuple[MorphableModel, list[str]]:
    """Register every scan in a folder to ``reference`` and bootstrap a model (paper §3).

    Each scan (``.obj/.ply/.glb``) needs its 3D landmarks beside it (``SCAN.ljson`` or
    ``SCAN.txt``, see :mod:`mitsuface.io.scan`).  A scan that cannot be read or registered
    is reported and skipped.  Then :func:`mitsuface.model.registration.bootstrap_model`
    runs ``rounds`` rounds of build, refit, refine, rebuild.

    Returns:
        (the model, report lines: one per scan, then the rounds).
    Raises:
        InputFileError: no scans in the folder; ValueError: fewer than 3 scans usable.
    """
    import dataclasses
    import warnings

    from ..io.errors import InputFileError
    from ..io.scan import SCAN_SUFFIXES, check_landmarks_on_scan, load_scan, load_scan_landmarks
    from .registration import Registration, RegistrationSettings, bootstrap_model

    folder = Path(folder)
    if not folder.is_dir():
        raise InputFileError(folder, "a folder of scans with their landmark files", "no such folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in SCAN_SUFFIXES and not p.name.startswith("."))
    if not files:
        raise InputFileError(folder, f"scans ({', '.join(SCAN_SUFFIXES)}) with landmark files", "none")
    report_lines = []
    scans, lms, names = [], [], []
    for i, f in enumerate(files):
        lf = _landmark_file(f)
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
    return dataclasses.replace(model, metadata=meta), report_lines
