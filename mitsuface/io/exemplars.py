"""Reading exemplar faces in correspondence: meshes, or cylindrical range scans as in the paper.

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
stay in correspondence.  :func:`mitsuface.model.build.build_model` makes the PCA model.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from ..model.build import Exemplars
from .errors import InputFileError
from .mesh import Mesh, load_mesh

__all__ = ["EXEMPLAR_SUFFIXES", "load_exemplars", "read_cylinder_scan", "cylinder_to_mesh"]


EXEMPLAR_SUFFIXES = (".ply", ".obj", ".glb", ".npz")


_SCAN_KEYS = ("radius", "rgb", "h", "phi")


def read_cylinder_scan(path) -> dict[str, np.ndarray]:
    """Read a cylindrical scan ``.npz`` (``radius``, ``rgb``, ``h``, ``phi``)."""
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


def _list_sources(source) -> list[Path]:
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
    files = _list_sources(source)
    report = progress or (lambda stage, frac: None)
    scans = [f for f in files if f.suffix.lower() == ".npz"]
    if scans and len(scans) != len(files):
        raise InputFileError(scans[0], "exemplars of one kind (all meshes or all cylindrical scans)",
                             f"{len(scans)} scans among {len(files)} files")
    return _load_scans(files, missing, report) if scans else _load_meshes(files, report)


def _scan_grids(files: list[Path], missing: str) -> tuple[list[dict], np.ndarray]:
    """Every scan's grid and the (H, W) mask of the grid points present in all of them."""
    grids, keep, g0 = [], None, None
    for f in files:
        g = read_cylinder_scan(f)
        grids.append(g)
        R = np.asarray(g["radius"], np.float64)
        C = np.asarray(g["rgb"], np.float64)
        ok = np.isfinite(R) & (R > 0)
        if C.shape == R.shape + (3,):
            ok &= np.all(np.isfinite(C), axis=2)
        if keep is None:
            g0, keep = g, ok
        else:
            if R.shape != g0["radius"].shape or not (np.allclose(g["h"], g0["h"]) and
                                                     np.allclose(g["phi"], g0["phi"])):
                raise InputFileError(f, f"a scan on the grid of {files[0].name} "
                                     f"({g0['radius'].shape[0]} x {g0['radius'].shape[1]} h, phi samples)",
                                     f"a {R.shape[0]} x {R.shape[1]} grid or other h/phi values")
            keep = keep & ok
        if missing == "error" and not np.all(ok):
            raise InputFileError(f, "a scan without missing samples",
                                 f"{int(np.sum(~ok))} missing (use missing='drop')")
    return grids, keep


def _load_scans(files: list[Path], missing: str, report) -> Exemplars:
    grids, keep = _scan_grids(files, missing)
    m = len(files)
    shapes = colors = ref_tris = None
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


def _check_correspondence(f: Path, mesh, ref, ref_name: str) -> None:
    """``mesh`` has the vertex count, triangles and colour presence of the first exemplar ``ref``."""
    n, ref_tris, has_colour = ref.n_vertices, ref.triangles, ref.colors is not None
    if mesh.n_vertices != n or mesh.triangles.shape != ref_tris.shape:
        raise InputFileError(f, f"{n} vertices and {ref_tris.shape[0]} triangles like {ref_name} "
                             "(exemplars in correspondence)",
                             f"{mesh.n_vertices} vertices and {mesh.triangles.shape[0]} triangles")
    if not np.array_equal(mesh.triangles, ref_tris):
        bad = int(np.argmax(np.any(mesh.triangles != ref_tris, axis=1)))
        raise InputFileError(f, f"the same triangles as {ref_name} (exemplars in correspondence)",
                             f"triangle {bad} = {mesh.triangles[bad].tolist()} instead of "
                             f"{ref_tris[bad].tolist()}")
    if (mesh.colors is not None) != has_colour:
        raise InputFileError(f, "vertex colours" if has_colour else "no vertex colours",
                             f"{'none' if has_colour else 'vertex colours'} "
                             f"(unlike {ref_name}: colour all exemplars or none)")


def _load_meshes(files: list[Path], report) -> Exemplars:
    m = len(files)
    ref = load_mesh(files[0])
    n, has_colour = ref.n_vertices, ref.colors is not None
    shapes = np.empty((m, 3 * n), np.float32)
    colors = np.empty((m, 3 * n), np.float32) if has_colour else None
    for i, f in enumerate(files):
        mesh = ref if i == 0 else load_mesh(f)
        if i:
            _check_correspondence(f, mesh, ref, files[0].name)
        shapes[i] = mesh.vertices.reshape(-1)
        if has_colour:
            colors[i] = mesh.colors.reshape(-1)
        report("reading", (i + 1) / m)
    return Exemplars(shapes, colors, ref.triangles, tuple(f.stem for f in files))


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
