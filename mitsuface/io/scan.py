"""Reading 3D face scans and their 3D landmarks, with the checks registration needs.

A scan is a triangle mesh in its own frame, units and topology (not in correspondence
with any model): OBJ with an MTL file naming a texture (``map_Kd``), PLY with per-vertex
colours, or glTF binary (through trimesh; vertex colours or a base-colour texture).

3D landmarks (68 iBUG points, scan coordinates) come as

* menpo LJSON (``.ljson``): ``groups -> <name> -> landmarks -> points`` plus ``labels``
  with a ``mask`` per label.  menpo's 3D face landmarkers write the points *grouped by
  label* (``chin``, ``leye``, ``reye``, ``leyebrow``, ``nose``, ``reyebrow``, ``mouth``),
  not in iBUG order; when the labels are those, the points are reordered to iBUG order
  (jaw 0-16, ``leyebrow`` 17-21, ``reyebrow`` 22-26, ``nose`` 27-35, ``leye`` 36-41,
  ``reye`` 42-47, ``mouth`` 48-67; "l"/"r" are iBUG's first brow / first eye).  The
  older LJSON v1 layout (``landmarks`` list of ``{"point": [...]}``) is read in file order.
* plain text: n lines of three numbers ``x y z`` (``#`` comments allowed).

Checks (each raises :class:`InputFileError` naming the file, or warns): no faces, NaN or
infinite vertices, several large connected components (the small fragments a scanner
leaves are dropped with a warning), non-manifold edges (warning), a landmark file with
the wrong number of points, landmarks that do not lie on the scan (e.g. metres against
millimetres: the factor is named), and scan units that are not millimetres (detected
from the face's size; registration converts and says so).
"""
from __future__ import annotations

import json
import logging
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputFileError

__all__ = ["Scan", "load_scan", "load_scan_landmarks", "check_landmarks_on_scan", "detect_units_to_mm",
           "scan_vertex_colors", "sample_texture", "LJSON_IBUG_GROUPS", "ScanWarning", "SCAN_SUFFIXES"]

log = logging.getLogger(__name__)

SCAN_SUFFIXES = (".obj", ".ply", ".glb")

LJSON_IBUG_GROUPS = (("chin", 17), ("leyebrow", 5), ("reyebrow", 5), ("nose", 9), ("leye", 6),
                     ("reye", 6), ("mouth", 20))
"""menpo's face labels in iBUG order with their point counts (sum 68)."""

SMALL_FRAGMENT_FRACTION = 0.05
"""Connected components holding fewer than this fraction of the vertices are dropped."""

FACE_WIDTH_MM = (90.0, 220.0)
"""Plausible distance between iBUG jaw points 0 and 16 of an adult face, mm."""


class ScanWarning(UserWarning):
    """Something about a scan that registration can cope with but the user should know."""


@dataclass(frozen=True, eq=False)
class Scan:
    """A textured scan in its own coordinates.

    Attributes:
        vertices: (n, 3) float64 positions, the file's frame and units.
        triangles: (F, 3) int32.
        colors: (n, 3) float32 linear RGB per vertex, or None.
        texcoords: (T, 2) float32 UVs (v up), or None; face_texcoords (F, 3) int32.
        texture: (H, W, 3) float32 linear RGB, row 0 at the top (v = 1), or None.
        source: the file it came from.
        notes: what the checks found and did (dropped fragments, non-manifold edges).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray | None = None
    texcoords: np.ndarray | None = None
    face_texcoords: np.ndarray | None = None
    texture: np.ndarray | None = None
    source: str = ""
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def has_color(self) -> bool:
        return self.colors is not None or (self.texture is not None and self.texcoords is not None)

    def transformed(self, similarity) -> "Scan":
        """The scan with ``similarity.apply`` applied to its vertices."""
        import dataclasses

        return dataclasses.replace(self, vertices=similarity.apply(self.vertices))


# ------------------------------------------------------------------ textures
def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a texture at UVs (v up, row 0 at v = 1), edges clamped.

    Args:
        texture: (H, W, 3) float image.  uv: (k, 2) UVs.
    Returns:
        (k, 3) float32.
    """
    T = np.asarray(texture, np.float32)
    H, W = T.shape[:2]
    u = np.asarray(uv, np.float64)[:, 0]
    v = np.asarray(uv, np.float64)[:, 1]
    x = np.clip(u * W - 0.5, 0, W - 1)
    y = np.clip((1.0 - v) * H - 0.5, 0, H - 1)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = T[y0, x0] * (1 - fx) + T[y0, x1] * fx
    bot = T[y1, x0] * (1 - fx) + T[y1, x1] * fx
    return (top * (1 - fy) + bot * fy).astype(np.float32)


def scan_vertex_colors(scan: Scan) -> np.ndarray | None:
    """Per-vertex linear RGB of a scan: its vertex colours, or the texture at the vertices' UVs
    (averaged over a vertex's corners where it lies on a seam).  None when it has no colour."""
    if scan.colors is not None:
        return scan.colors
    if scan.texture is None or scan.texcoords is None:
        return None
    corner = sample_texture(scan.texture, scan.texcoords[scan.face_texcoords.reshape(-1)])
    acc = np.zeros((scan.n_vertices, 3))
    cnt = np.zeros(scan.n_vertices)
    idx = scan.triangles.reshape(-1)
    np.add.at(acc, idx, corner)
    np.add.at(cnt, idx, 1.0)
    return (acc / np.maximum(cnt, 1)[:, None]).astype(np.float32)


def _obj_texture_path(path: Path) -> Path | None:
    """The ``map_Kd`` image of the first material library an OBJ names, if any."""
    mtl_names = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.startswith("mtllib"):
                mtl_names.append(line.split(None, 1)[1].strip())
    for name in mtl_names:
        mtl = (path.parent / name)
        if not mtl.is_file():
            raise InputFileError(path, f"its material library {name} beside it", "no such file")
        for line in mtl.read_text(encoding="utf-8", errors="replace").splitlines():
            tok = line.strip().split(None, 1)
            if len(tok) == 2 and tok[0] == "map_Kd":
                tex = path.parent / tok[1].strip().split()[-1]
                if not tex.is_file():
                    raise InputFileError(mtl, f"the texture {tok[1].strip()} it names", "no such file")
                return tex
    return None


def _glb_texture(path: Path) -> np.ndarray | None:
    import trimesh

    from .image import srgb_decode

    try:
        scene = trimesh.load(str(path), process=False, force="scene")
        g = next(iter(scene.geometry.values()))
        mat = getattr(g.visual, "material", None)
        img = getattr(mat, "baseColorTexture", None) or getattr(mat, "image", None)
    except Exception:  # no texture (or none trimesh understands)
        return None
    if img is None:
        return None
    a = np.asarray(img.convert("RGB"), np.float32) / 255.0
    return srgb_decode(a).astype(np.float32)


# ------------------------------------------------------------------ checks
def _components(n: int, triangles: np.ndarray) -> np.ndarray:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    T = triangles.astype(np.int64)
    rows = np.concatenate([T[:, 0], T[:, 1], T[:, 2]])
    cols = np.concatenate([T[:, 1], T[:, 2], T[:, 0]])
    A = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    _, labels = connected_components(A, directed=False)
    return labels


def _non_manifold_edges(triangles: np.ndarray) -> int:
    T = triangles.astype(np.int64)
    e = np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e[:, 0] * (int(T.max()) + 1) + e[:, 1], return_counts=True)
    return int(np.sum(counts > 2))


def _keep_main_component(path: Path, V, T, C, FT):
    """Drop small fragments (warning); refuse several large components."""
    labels = _components(V.shape[0], T)
    used = np.zeros(V.shape[0], bool)
    used[T.reshape(-1)] = True
    sizes = np.bincount(labels[used], minlength=labels.max() + 1)
    order = np.argsort(sizes)[::-1]
    notes = []
    if np.sum(sizes > 0) > 1:
        big = order[0]
        rest = sizes[order[1]] / max(sizes.sum(), 1)
        if rest >= SMALL_FRAGMENT_FRACTION:
            raise InputFileError(path, "one connected scan surface (small fragments are dropped)",
                                 f"{int(np.sum(sizes > 0))} components, the second with {sizes[order[1]]} of "
                                 f"{int(sizes.sum())} vertices ({rest:.0%}); keep only the face in the file")
        keep_v = (labels == big) & used
        ktri = np.all(keep_v[T], axis=1)
        dropped = int(used.sum() - keep_v.sum())
        msg = f"{path.name}: dropped {int(np.sum(sizes > 0)) - 1} small fragments ({dropped} vertices)"
        warnings.warn(msg, ScanWarning, stacklevel=3)
        notes.append(msg)
        new_id = np.cumsum(keep_v) - 1
        V, T = V[keep_v], new_id[T[ktri]]
        C = None if C is None else C[keep_v]
        FT = None if FT is None else FT[ktri]
    elif not np.all(used):
        new_id = np.cumsum(used) - 1
        V, T, C = V[used], new_id[T], None if C is None else C[used]
    nm = _non_manifold_edges(T)
    if nm:
        msg = f"{path.name}: {nm} non-manifold edges (shared by more than two triangles)"
        warnings.warn(msg, ScanWarning, stacklevel=3)
        notes.append(msg)
    return V, T.astype(np.int32), C, FT, tuple(notes)


def load_scan(path) -> Scan:
    """Read a scan: OBJ (+ MTL + texture), PLY (vertex colours) or GLB.

    Returns:
        A :class:`Scan` in the file's coordinates.
    Raises:
        InputFileError: unreadable file, no faces, NaN vertices, several large components,
            a missing texture the MTL names.
    """
    from .image import read_image
    from .mesh import load_mesh

    path = Path(path)
    if path.suffix.lower() not in SCAN_SUFFIXES:
        raise InputFileError(path, f"a scan ({', '.join(SCAN_SUFFIXES)})", f"suffix {path.suffix!r}")
    mesh = load_mesh(path)
    texture = None
    if path.suffix.lower() == ".obj" and mesh.texcoords is not None:
        tex = _obj_texture_path(path)
        if tex is not None:
            texture = read_image(tex)
    elif path.suffix.lower() == ".glb" and mesh.texcoords is not None:
        texture = _glb_texture(path)
    V = mesh.vertices.astype(np.float64)
    T = mesh.triangles.astype(np.int64)
    FT = mesh.face_texcoords
    if mesh.texcoords is not None and FT is None:
        FT = mesh.triangles
    V, T, C, FT, notes = _keep_main_component(path, V, T, mesh.colors, FT)
    uv = mesh.texcoords if texture is not None or mesh.colors is None else None
    if texture is None:
        uv = FT = None
    if T.shape[0] < 100:
        raise InputFileError(path, "a scan surface (at least 100 triangles)", f"{T.shape[0]} triangles")
    return Scan(V, T, C, uv, None if FT is None else np.asarray(FT, np.int32), texture, str(path), notes)


# ------------------------------------------------------------------ landmarks
def _read_ljson(path: Path) -> np.ndarray:
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputFileError(path, "a menpo LJSON file (JSON)", f"unparsable data ({e})") from None
    if isinstance(d.get("landmarks"), list):  # LJSON v1
        try:
            return np.array([p["point"] for p in d["landmarks"]], np.float64)
        except (KeyError, TypeError, ValueError):
            raise InputFileError(path, "LJSON v1 'landmarks': [{'point': [x, y, z]}, ...]", "other data") from None
    groups = d.get("groups")
    if not isinstance(groups, dict) or not groups:
        raise InputFileError(path, "an LJSON 'groups' object", f"keys {sorted(d)[:6]}")
    name, g = next(iter(groups.items()))
    try:
        P = np.array(g["landmarks"]["points"], np.float64)
    except (KeyError, TypeError, ValueError):
        raise InputFileError(path, f"group {name!r} with landmarks.points", "none") from None
    labels = {lab.get("label"): list(lab.get("mask", [])) for lab in g.get("labels", [])}
    if set(labels) == {n for n, _ in LJSON_IBUG_GROUPS} and P.shape[0] == 68:
        order = []
        for lab, count in LJSON_IBUG_GROUPS:
            if len(labels[lab]) != count:
                raise InputFileError(path, f"label {lab!r} with {count} points", f"{len(labels[lab])}")
            order.extend(labels[lab])
        if sorted(order) != list(range(68)):
            raise InputFileError(path, "label masks covering points 0..67 once each", "overlapping masks")
        P = P[np.array(order)]
    return P


def _read_text_points(path: Path) -> np.ndarray:
    rows = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        s = line.split("#", 1)[0].replace(",", " ").strip()
        if not s or s in ("{", "}") or ":" in s:
            continue
        try:
            vals = [float(x) for x in s.split()]
        except ValueError:
            raise InputFileError(path, "lines of three numbers 'x y z'", f"line {lineno}: {line[:60]!r}") from None
        if len(vals) != 3:
            raise InputFileError(path, "lines of three numbers 'x y z'", f"line {lineno} with {len(vals)} numbers")
        rows.append(vals)
    return np.array(rows, np.float64).reshape(-1, 3)


def load_scan_landmarks(path, expected: int = 68) -> np.ndarray:
    """Read 3D landmarks (LJSON or a plain ``x y z`` text file), in iBUG order.

    Returns:
        (expected, 3) float64 in the scan's coordinates.
    Raises:
        InputFileError: missing/unparsable file, wrong point count, NaN coordinates.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "a 3D landmark file (.ljson or x y z text)", "no such file")
    P = _read_ljson(path) if path.suffix.lower() in (".ljson", ".json") else _read_text_points(path)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputFileError(path, "3D points (x, y, z)", f"points of shape {P.shape}")
    if P.shape[0] != expected:
        raise InputFileError(path, f"{expected} 3D landmarks (iBUG 68)", f"{P.shape[0]} points")
    if not np.all(np.isfinite(P)):
        raise InputFileError(path, "finite landmark coordinates", "NaN or infinite values")
    return P


def detect_units_to_mm(landmarks: np.ndarray) -> float:
    """Factor that brings a face's iBUG landmarks to millimetres (1, 10, 25.4 or 1000).

    Judged from the jaw width (points 0-16), plausible for adult faces in
    :data:`FACE_WIDTH_MM`.  Raises ValueError when no factor fits.
    """
    width = float(np.linalg.norm(np.asarray(landmarks)[16] - np.asarray(landmarks)[0]))
    for factor in (1.0, 1000.0, 10.0, 25.4):
        if FACE_WIDTH_MM[0] <= width * factor <= FACE_WIDTH_MM[1]:
            return factor
    raise ValueError(f"a jaw width (landmarks 0 to 16) of {width:.4g} scan units fits no unit "
                     f"(mm, cm, inch, m) for a face of {FACE_WIDTH_MM[0]:.0f}-{FACE_WIDTH_MM[1]:.0f} mm")


def check_landmarks_on_scan(landmarks: np.ndarray, scan: Scan, landmark_path) -> None:
    """Refuse landmarks that are not on the scan (other units, other frame).

    The median distance from a landmark to the nearest scan vertex must be below 10 % of the
    scan's size; a size ratio near 1000 or 10 is reported as a units mismatch.
    """
    from scipy.spatial import cKDTree

    L = np.asarray(landmarks, np.float64)
    V = scan.vertices
    size = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    d, _ = cKDTree(V).query(L)
    med = float(np.median(d))
    if med <= 0.1 * size:
        return
    lsize = float(np.linalg.norm(L.max(axis=0) - L.min(axis=0)))
    ratio = size / max(lsize, 1e-12)
    hint = ""
    for f, name in ((1000.0, "metres vs millimetres"), (10.0, "centimetres vs millimetres"),
                    (25.4, "inches vs millimetres")):
        if abs(np.log(ratio / f)) < 0.7 or abs(np.log(ratio * f)) < 0.7:
            hint = f" (the landmarks span {lsize:.4g} units, the scan {size:.4g}: {name}?)"
    raise InputFileError(landmark_path, f"landmarks on the scan {Path(scan.source).name}",
                         f"landmarks a median {med:.4g} units from the surface (scan size {size:.4g}){hint}")
