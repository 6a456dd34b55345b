"""Triangle meshes with per-vertex colour and optional UVs: PLY, OBJ and GLB.

Colour conventions at the file boundary (inside the program colours are *linear* RGB in
[0, 1]):

* PLY: ``uchar red/green/blue`` vertex properties, sRGB-encoded 8-bit (what MeshLab and
  most viewers display).  Float colour properties are read as sRGB-encoded in [0, 1].
* OBJ: the common ``v x y z r g b`` extension with sRGB-encoded floats in [0, 1] (6
  decimals).  A texture goes to ``<name>.png`` (sRGB 8-bit) referenced by ``<name>.mtl``.
  UVs are ``vt`` lines with their own per-corner indices (``f v/vt``), so seams need no
  duplicated vertices.
* GLB (through trimesh): ``COLOR_0`` is *linear* by the glTF 2.0 specification, so linear
  colours are stored as normalised 8-bit without encoding (dark colours lose some
  precision); a texture is stored sRGB-encoded as the base-colour PNG.  glTF has one UV
  per vertex, so with seams the vertices are split per distinct (vertex, UV) corner —
  reading such a GLB back gives more vertices than were written.  Positions are written
  in model units (mm) as given, not converted to glTF's metres (scale in the viewer).

UVs are (u, v) with v up, in [0, 1], row 0 of a texture image at the top (v = 1).

All writes are atomic (temporary file beside the destination, then ``os.replace``) and
every argument is checked before anything is written, so a failure never clobbers a good
existing file.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..model.uv import split_uv_seams
from .errors import InputFileError
from .image import to_srgb8, atomic_output, srgb_decode, srgb_encode, write_png

__all__ = ["Mesh", "save_mesh", "load_mesh", "orient_outward", "MESH_SUFFIXES"]

MESH_SUFFIXES = (".ply", ".obj", ".glb")


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh read from a file.

    Attributes:
        vertices: (n, 3) float32 positions, in the file's units.
        triangles: (F, 3) int32 vertex indices (winding as in the file).
        colors: (n, 3) float32 linear RGB in [0, 1], or None.
        texcoords: (T, 2) float32 UVs (v up), or None.
        face_texcoords: (F, 3) int32 indices into ``texcoords`` per corner, or None.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray | None = None
    texcoords: np.ndarray | None = None
    face_texcoords: np.ndarray | None = None

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.vertices, dtype=np.float32)
        t = np.ascontiguousarray(self.triangles, dtype=np.int32)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"Mesh: vertices must be (n, 3), got {v.shape}")
        if t.ndim != 2 or t.shape[1] != 3:
            raise ValueError(f"Mesh: triangles must be (F, 3), got {t.shape}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "triangles", t)
        if self.colors is not None:
            c = np.ascontiguousarray(self.colors, dtype=np.float32)
            if c.shape != v.shape:
                raise ValueError(f"Mesh: colors must be {v.shape}, got {c.shape}")
            object.__setattr__(self, "colors", c)
        if self.texcoords is not None:
            object.__setattr__(self, "texcoords", np.ascontiguousarray(self.texcoords, np.float32))
            ft = self.face_texcoords if self.face_texcoords is not None else t
            object.__setattr__(self, "face_texcoords", np.ascontiguousarray(ft, np.int32))

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])


def orient_outward(vertices, triangles) -> tuple[np.ndarray, bool]:
    """Make the triangle winding counter-clockwise seen from outside.

    Uses the sign of sum_f (area normal_f . (centre_f - centroid)): positive when the
    normals point away from the centroid, which holds for closed heads and for the
    open, bulging face masks of morphable models.  Models differ in winding (the BFM's
    ``tl`` is clockwise), so loaders call this once on the mean shape.

    Args:
        vertices: (n, 3) positions; triangles: (F, 3) vertex ids.
    Returns:
        ((F, 3) int32 triangles, flipped) where ``flipped`` says whether the winding was
        reversed.
    """
    V = np.asarray(vertices, np.float64).reshape(-1, 3)
    T = np.asarray(triangles, np.int64).reshape(-1, 3)
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    normals = np.cross(b - a, c - a)
    score = float(np.sum(normals * ((a + b + c) / 3.0 - V.mean(axis=0))))
    if score < 0:
        return np.ascontiguousarray(T[:, [0, 2, 1]], dtype=np.int32), True
    return T.astype(np.int32), False


# =================================================================== writing
def _check_inputs(vertices, triangles, colors, texcoords, face_texcoords, texture):
    V = np.asarray(vertices, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"vertices must be (n, 3), got shape {V.shape}")
    if not np.all(np.isfinite(V)):
        raise ValueError(f"vertices contain NaN or infinity ({int(np.sum(~np.isfinite(V)))} values); "
                         "refusing to write the mesh")
    T = np.asarray(triangles)
    if T.ndim != 2 or T.shape[1] != 3:
        raise ValueError(f"triangles must be (F, 3), got shape {T.shape}")
    if T.size and not np.issubdtype(T.dtype, np.integer):
        if not np.all(T == np.round(T)):
            raise ValueError("triangle indices must be integers")
    T = T.astype(np.int64)
    n = V.shape[0]
    if T.size and (T.min() < 0 or T.max() >= n):
        raise ValueError(f"triangle indices must be in [0, {n}), found {T.min()}..{T.max()}")
    C = None
    if colors is not None:
        C = np.asarray(colors, dtype=np.float64)
        if C.shape != (n, 3):
            raise ValueError(f"colors must be ({n}, 3) linear RGB, got shape {C.shape}")
        if not np.all(np.isfinite(C)):
            raise ValueError("colors contain NaN or infinity")
    UV = FT = None
    if texcoords is not None:
        UV = np.asarray(texcoords, dtype=np.float64)
        if UV.ndim != 2 or UV.shape[1] != 2 or not np.all(np.isfinite(UV)):
            raise ValueError(f"texcoords must be finite (T, 2), got shape {UV.shape}")
        if face_texcoords is None:
            if UV.shape[0] != n:
                raise ValueError(f"{UV.shape[0]} texcoords for {n} vertices: give face_texcoords "
                                 "(F, 3) when UVs are not one per vertex")
            FT = T
        else:
            FT = np.asarray(face_texcoords).astype(np.int64)
            if FT.shape != T.shape:
                raise ValueError(f"face_texcoords must be {T.shape}, got {FT.shape}")
            if FT.size and (FT.min() < 0 or FT.max() >= UV.shape[0]):
                raise ValueError(f"face_texcoords must be in [0, {UV.shape[0]})")
    elif face_texcoords is not None:
        raise ValueError("face_texcoords given without texcoords")
    TEX = None
    if texture is not None:
        if UV is None:
            raise ValueError("a texture needs texcoords")
        TEX = np.asarray(texture, dtype=np.float32)
        if TEX.ndim != 3 or TEX.shape[2] != 3 or not np.all(np.isfinite(TEX)):
            raise ValueError(f"texture must be finite (H, W, 3) linear RGB, got shape {TEX.shape}")
    return V, T, C, UV, FT, TEX


def save_mesh(path, vertices, triangles, colors=None, texcoords=None, face_texcoords=None,
              texture=None, vertex_scalars: dict | None = None) -> Path:
    """Write a triangle mesh as PLY (binary), OBJ or GLB, chosen by the file suffix.

    Args:
        path: ``.ply``, ``.obj`` or ``.glb``.
        vertices: (n, 3) positions (model units, mm).
        triangles: (F, 3) vertex indices, counter-clockwise seen from outside.
        colors: optional (n, 3) *linear* RGB in [0, 1] per vertex (clipped on writing).
        texcoords: optional (T, 2) UVs, v up.
        face_texcoords: optional (F, 3) indices into ``texcoords`` per corner; when
            omitted, ``texcoords`` must have one UV per vertex.
        texture: optional (H, W, 3) linear float image (row 0 at the top); written as
            ``<stem>.png`` beside the mesh (OBJ: with ``<stem>.mtl``; PLY: named in a
            ``TextureFile`` comment; GLB: embedded).
        vertex_scalars: optional name -> (n,) float values per vertex, written as float
            vertex properties of that name (PLY only; e.g. ``std_mm``).
    Returns:
        The path of the mesh file.
    Raises:
        ValueError: bad arguments (checked before anything is written).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ValueError(f"{path}: unknown mesh format {suffix!r}; use one of {', '.join(MESH_SUFFIXES)}")
    V, T, C, UV, FT, TEX = _check_inputs(vertices, triangles, colors, texcoords, face_texcoords, texture)
    scalars = {}
    for name, values in (vertex_scalars or {}).items():
        a = np.asarray(values, np.float32).reshape(-1)
        if suffix != ".ply" or not str(name).isidentifier() or a.shape[0] != V.shape[0] or not np.all(np.isfinite(a)):
            raise ValueError(f"{path}: vertex scalar {name!r}: expected {V.shape[0]} finite values for a .ply, "
                             f"got {a.shape[0]} for a {suffix}")
        scalars[str(name)] = a
    if suffix == ".ply":
        _write_ply(path, V, T, C, UV, FT, TEX, scalars)
    elif suffix == ".obj":
        _write_obj(path, V, T, C, UV, FT, TEX)
    else:
        _write_glb(path, V, T, C, UV, FT, TEX)
    return path


def _write_ply(path, V, T, C, UV, FT, TEX, scalars=None) -> None:
    n, F = V.shape[0], T.shape[0]
    scalars = scalars or {}
    per_vertex_uv = UV is not None and (FT is T or np.array_equal(FT, T)) and UV.shape[0] == n
    vfields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if C is not None:
        vfields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if per_vertex_uv:
        vfields += [("s", "<f4"), ("t", "<f4")]
    vfields += [(name, "<f4") for name in scalars]
    vert = np.empty(n, dtype=vfields)
    vert["x"], vert["y"], vert["z"] = V[:, 0], V[:, 1], V[:, 2]
    if C is not None:
        c8 = to_srgb8(C)
        vert["red"], vert["green"], vert["blue"] = c8[:, 0], c8[:, 1], c8[:, 2]
    if per_vertex_uv:
        vert["s"], vert["t"] = UV[:, 0], UV[:, 1]
    for name, a in scalars.items():
        vert[name] = a
    ffields = [("n", "u1"), ("v", "<i4", (3,))]
    corner_uv = UV is not None and not per_vertex_uv
    if corner_uv:
        ffields += [("nt", "u1"), ("uv", "<f4", (6,))]
    face = np.empty(F, dtype=ffields)
    face["n"] = 3
    face["v"] = T
    if corner_uv:
        face["nt"] = 6
        face["uv"] = UV[FT].reshape(F, 6)
    lines = ["ply", "format binary_little_endian 1.0", "comment written by mitsuface",
             "comment vertex colours are sRGB-encoded 8-bit"]
    if TEX is not None:
        lines.append(f"comment TextureFile {path.stem}.png")
    lines += [f"element vertex {n}", "property float x", "property float y", "property float z"]
    if C is not None:
        lines += ["property uchar red", "property uchar green", "property uchar blue"]
    if per_vertex_uv:
        lines += ["property float s", "property float t"]
    lines += [f"property float {name}" for name in scalars]
    lines += [f"element face {F}", "property list uchar int vertex_indices"]
    if corner_uv:
        lines.append("property list uchar float texcoord")
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("ascii")
    if TEX is not None:
        write_png(path.with_suffix(".png"), TEX)
    with atomic_output(path, ".ply") as tmp:
        with open(tmp, "wb") as f:
            f.write(header)
            f.write(vert.tobytes())
            f.write(face.tobytes())


def _fmt_rows(a: np.ndarray, row: str) -> str:
    """Format the rows of a 2-D array with one printf-style row pattern (fast)."""
    if a.shape[0] == 0:
        return ""
    return (row * a.shape[0]) % tuple(a.reshape(-1).tolist())


def _write_obj(path, V, T, C, UV, FT, TEX) -> None:
    parts = ["# written by mitsuface\n"]
    if C is not None:
        parts.append("# vertex colours: sRGB-encoded floats in [0, 1] after x y z\n")
    if TEX is not None:
        parts.append(f"mtllib {path.stem}.mtl\n")
    if C is not None:
        enc = np.clip(srgb_encode(np.clip(C, 0.0, 1.0)).astype(np.float64), 0.0, 1.0)
        parts.append(_fmt_rows(np.hstack([V, enc]), "v %.8g %.8g %.8g %.6f %.6f %.6f\n"))
    else:
        parts.append(_fmt_rows(V, "v %.8g %.8g %.8g\n"))
    if UV is not None:
        parts.append(_fmt_rows(UV, "vt %.8g %.8g\n"))
    if TEX is not None:
        parts.append("usemtl face\n")
    if UV is not None:
        idx = np.stack([T + 1, FT + 1], axis=2).reshape(-1, 6)  # v1 t1 v2 t2 v3 t3
        parts.append(_fmt_rows(idx, "f %d/%d %d/%d %d/%d\n"))
    else:
        parts.append(_fmt_rows(T + 1, "f %d %d %d\n"))
    if TEX is not None:
        write_png(path.with_suffix(".png"), TEX)
        mtl = (f"# written by mitsuface\nnewmtl face\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\n"
               f"map_Kd {path.stem}.png\n")
        with atomic_output(path.with_suffix(".mtl"), ".mtl") as tmp:
            tmp.write_text(mtl, encoding="utf-8")
    with atomic_output(path, ".obj") as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.writelines(parts)


def _write_glb(path, V, T, C, UV, FT, TEX) -> None:
    import trimesh
    from PIL import Image

    if TEX is not None and C is not None:
        raise ValueError("GLB: give vertex colours or a texture, not both (glTF multiplies them)")
    if UV is not None:
        vid, uvid, tri = split_uv_seams(T, FT)
        verts, uv, cols = V[vid], UV[uvid], (C[vid] if C is not None else None)
    else:
        verts, tri, uv, cols = V, T, None, C
    mesh = trimesh.Trimesh(vertices=verts, faces=tri, process=False, validate=False)
    if TEX is not None:
        img = Image.fromarray(to_srgb8(TEX), "RGB")
        material = trimesh.visual.material.PBRMaterial(baseColorTexture=img, metallicFactor=0.0,
                                                       roughnessFactor=1.0)
        mesh.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    elif uv is not None:
        mesh.visual = trimesh.visual.TextureVisuals(uv=uv)
    elif cols is not None:
        lin8 = np.clip(np.rint(np.clip(cols, 0, 1) * 255.0), 0, 255).astype(np.uint8)
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.hstack(
            [lin8, np.full((lin8.shape[0], 1), 255, np.uint8)]))
    data = mesh.export(file_type="glb")
    with atomic_output(path, ".glb") as tmp:
        tmp.write_bytes(data)


# =================================================================== reading
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def load_mesh(path) -> Mesh:
    """Read a triangle mesh from PLY (ascii or binary), OBJ or GLB.

    Vertex order is kept exactly as in the file (meshes in correspondence depend on it).
    Colours are returned as linear RGB (see the module docstring for each format's
    encoding).

    Raises:
        InputFileError: missing, truncated or corrupt file; faces that are not
            triangles; no faces at all; non-finite coordinates; indices out of range.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise InputFileError(path, "a mesh file (.ply, .obj or .glb)", "no such file")
    if suffix == ".ply":
        mesh = _read_ply(path)
    elif suffix == ".obj":
        mesh = _read_obj(path)
    elif suffix in (".glb", ".gltf"):
        mesh = _read_glb(path)
    else:
        raise InputFileError(path, "a mesh file (.ply, .obj or .glb)", f"suffix {path.suffix!r}")
    _validate(path, mesh)
    return mesh


def _validate(path: Path, mesh: Mesh) -> None:
    if mesh.triangles.shape[0] == 0:
        raise InputFileError(path, "a triangle mesh", "no faces (a point cloud?)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise InputFileError(path, "finite vertex coordinates", "NaN or infinite values")
    n = mesh.n_vertices
    if mesh.triangles.min() < 0 or mesh.triangles.max() >= n:
        raise InputFileError(path, f"triangle indices in [0, {n})",
                             f"indices {mesh.triangles.min()}..{mesh.triangles.max()}")
    if mesh.texcoords is not None:
        m = mesh.texcoords.shape[0]
        ft = mesh.face_texcoords
        if ft.shape != mesh.triangles.shape or ft.min() < 0 or ft.max() >= m:
            raise InputFileError(path, f"texture indices in [0, {m})", "indices out of range")


# ------------------------------------------------------------------ PLY
def _ply_header(path: Path, data: bytes):
    if not data.startswith(b"ply"):
        raise InputFileError(path, "a PLY file (starting with 'ply')", f"{data[:16]!r}")
    end = data.find(b"end_header")
    if end < 0:
        raise InputFileError(path, "a PLY header ending with 'end_header'", "no end_header")
    nl = data.find(b"\n", end)
    body_start = len(data) if nl < 0 else nl + 1
    try:
        text = data[:end].decode("ascii")
    except UnicodeDecodeError:
        raise InputFileError(path, "an ASCII PLY header", "non-ASCII bytes in the header") from None
    fmt = None
    elements: list[dict] = []
    comments = []
    for raw in text.splitlines()[1:]:
        tok = raw.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1] if len(tok) > 1 else None
        elif tok[0] in ("comment", "obj_info"):
            comments.append(raw[len(tok[0]):].strip())
        elif tok[0] == "element":
            try:
                elements.append({"name": tok[1], "count": int(tok[2]), "props": []})
            except (IndexError, ValueError):
                raise InputFileError(path, "'element <name> <count>'", repr(raw)) from None
        elif tok[0] == "property":
            if not elements:
                raise InputFileError(path, "'element' before 'property'", repr(raw))
            try:
                if tok[1] == "list":
                    elements[-1]["props"].append((tok[4], _PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]]))
                else:
                    elements[-1]["props"].append((tok[2], _PLY_TYPES[tok[1]], None))
            except (IndexError, KeyError):
                raise InputFileError(path, "a PLY property of a known type", repr(raw)) from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputFileError(path, "PLY format ascii, binary_little_endian or binary_big_endian",
                             repr(fmt))
    return fmt, elements, comments, body_start


def _ply_binary_element(path, data, offset, el, endian):
    """Parse one binary element; lists must have the same length in every row."""
    count, props = el["count"], el["props"]
    # read the first row's list lengths
    pos = offset
    lengths = []
    for name, t, item in props:
        if item is None:
            pos += np.dtype(t).itemsize
        else:
            if pos + np.dtype(t).itemsize > len(data):
                raise InputFileError(path, f"{count} '{el['name']}' rows", "a truncated file")
            k = int(np.frombuffer(data, endian + t, 1, pos)[0]) if count else 0
            lengths.append(k)
            pos += np.dtype(t).itemsize + k * np.dtype(item).itemsize
    fields = []
    li = 0
    for name, t, item in props:
        if item is None:
            fields.append((name, endian + t))
        else:
            fields.append((name + "#n", endian + t))
            fields.append((name, endian + item, (lengths[li],)))
            li += 1
    dt = np.dtype(fields)
    need = dt.itemsize * count
    if offset + need > len(data):
        arr = None
    else:
        arr = np.frombuffer(data, dt, count, offset)
    ok = arr is not None and all(np.all(arr[name + "#n"] == lengths[i])
                                 for i, name in enumerate(n for n, _, it in props if it is not None))
    if not ok:
        # find out why: walk the rows (slow, only on bad or unusual files)
        pos = offset
        for row in range(count):
            for name, t, item in props:
                size = np.dtype(t).itemsize
                if pos + size > len(data):
                    raise InputFileError(path, f"{count} '{el['name']}' rows", f"a file truncated in row {row}")
                if item is None:
                    pos += size
                    continue
                k = int(np.frombuffer(data, endian + t, 1, pos)[0])
                if el["name"] == "face" and name in ("vertex_indices", "vertex_index") and k != 3:
                    raise InputFileError(path, "a triangle mesh (3 vertices per face)",
                                         f"face {row} with {k} vertices (triangulate the mesh first)")
                pos += size + k * np.dtype(item).itemsize
        if pos > len(data):
            raise InputFileError(path, f"{count} '{el['name']}' rows", "a truncated file")
        raise InputFileError(path, f"'{el['name']}' lists of one length", "lists of varying lengths")
    return arr, offset + need


def _ply_ascii(path, data, start, elements):
    lines = data[start:].decode("ascii", errors="replace").splitlines()
    li = 0
    out = {}
    for el in elements:
        rows = []
        for r in range(el["count"]):
            while li < len(lines) and not lines[li].strip():
                li += 1
            if li >= len(lines):
                raise InputFileError(path, f"{el['count']} '{el['name']}' rows", f"only {r} (truncated file)")
            rows.append(lines[li].split())
            li += 1
        out[el["name"]] = rows
    return out


_COLOR_NAMES = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))
_UV_NAMES = (("s", "t"), ("u", "v"), ("texture_u", "texture_v"), ("texture_s", "texture_t"))


def _decode_colours(raw: np.ndarray, integer: bool) -> np.ndarray:
    c = raw.astype(np.float64)
    c = c / 255.0 if integer else c
    return srgb_decode(np.clip(c, 0.0, 1.0))


def _read_ply(path: Path) -> Mesh:
    data = path.read_bytes()
    fmt, elements, comments, start = _ply_header(path, data)
    by_name = {el["name"]: el for el in elements}
    if "vertex" not in by_name:
        raise InputFileError(path, "a PLY 'vertex' element", "none")
    if "face" not in by_name:
        raise InputFileError(path, "a triangle mesh (a PLY 'face' element)", "no faces (a point cloud?)")
    vel, fel = by_name["vertex"], by_name["face"]
    vnames = [p[0] for p in vel["props"]]
    if not all(a in vnames for a in "xyz"):
        raise InputFileError(path, "vertex properties x, y, z", f"{vnames}")
    flist = [p for p in fel["props"] if p[2] is not None and p[0] in ("vertex_indices", "vertex_index")]
    if not flist:
        raise InputFileError(path, "a face list property 'vertex_indices'", f"{[p[0] for p in fel['props']]}")
    fkey = flist[0][0]
    tex_corner = [p for p in fel["props"] if p[2] is not None and p[0] == "texcoord"]
    colors = texcoords = face_tc = None
    cnames = next((c for c in _COLOR_NAMES if all(x in vnames for x in c)), None)
    uvnames = next((c for c in _UV_NAMES if all(x in vnames for x in c)), None)
    if fmt == "ascii":
        rows = _ply_ascii(path, data, start, elements)
        try:
            vrows = rows["vertex"]
            nprop = len(vel["props"])
            if any(p[2] is not None for p in vel["props"]) or any(len(r) != nprop for r in vrows):
                raise InputFileError(path, f"{nprop} numbers per vertex line", "lines of other lengths")
            varr = np.array(vrows, dtype=np.float64).reshape(-1, nprop)
            V = varr[:, [vnames.index(a) for a in "xyz"]]
            if cnames:
                integer = np.dtype(vel["props"][vnames.index(cnames[0])][1]).kind in "iu"
                colors = _decode_colours(varr[:, [vnames.index(a) for a in cnames]], integer)
            if uvnames:
                texcoords = varr[:, [vnames.index(a) for a in uvnames]]
            tris = []
            for r, row in enumerate(rows["face"]):
                # walk the row's properties in order
                pos = 0
                for name, t, item in fel["props"]:
                    if item is None:
                        pos += 1
                        continue
                    k = int(row[pos])
                    vals = row[pos + 1:pos + 1 + k]
                    if name == fkey:
                        if k != 3:
                            raise InputFileError(path, "a triangle mesh (3 vertices per face)",
                                                 f"face {r} with {k} vertices (triangulate the mesh first)")
                        tris.append([int(x) for x in vals])
                    pos += 1 + k
            T = np.array(tris, dtype=np.int64).reshape(-1, 3)
        except InputFileError:
            raise
        except (ValueError, IndexError) as e:
            raise InputFileError(path, "numbers in the PLY body", f"unparsable data ({e})") from None
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        offset = start
        arrays = {}
        for el in elements:
            arr, offset = _ply_binary_element(path, data, offset, el, endian)
            arrays[el["name"]] = arr
        va = arrays["vertex"]
        V = np.stack([va[a].astype(np.float64) for a in "xyz"], axis=1)
        if cnames:
            integer = va[cnames[0]].dtype.kind in "iu"
            colors = _decode_colours(np.stack([va[a] for a in cnames], axis=1), integer)
        if uvnames:
            texcoords = np.stack([va[a].astype(np.float64) for a in uvnames], axis=1)
        fa = arrays["face"]
        T = np.asarray(fa[fkey]).reshape(fel["count"], -1)
        if T.shape[1] != 3:
            raise InputFileError(path, "a triangle mesh (3 vertices per face)",
                                 f"faces with {T.shape[1]} vertices (triangulate the mesh first)")
        if tex_corner and texcoords is None:
            uv = np.asarray(fa["texcoord"], np.float64).reshape(fel["count"], -1)
            if uv.shape[1] == 6:
                texcoords = uv.reshape(-1, 2)
                face_tc = np.arange(texcoords.shape[0]).reshape(-1, 3)
    return Mesh(V, T, colors, texcoords, face_tc)


# ------------------------------------------------------------------ OBJ
def _obj_index(tok: str, count: int) -> int:
    """OBJ index (1-based, or negative = relative to the end so far) -> 0-based."""
    i = int(tok)
    return count + i if i < 0 else i - 1


def _read_obj(path: Path) -> Mesh:
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError:
        raise InputFileError(path, "an OBJ text file", "binary data") from None
    verts, cols, uvs, tris, ftc = [], [], [], [], []
    has_col = None
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s[0] == "#":
            continue
        tok = s.split()
        key = tok[0]
        try:
            if key == "v":
                vals = [float(x) for x in tok[1:]]
                if len(vals) not in (3, 4, 6, 7):
                    raise ValueError
                verts.append(vals[:3])
                this_col = len(vals) >= 6
                if has_col is None:
                    has_col = this_col
                if this_col != has_col:
                    raise InputFileError(path, "vertex colours on every 'v' line or on none",
                                         f"a change at line {lineno}")
                if this_col:
                    cols.append(vals[3:6] if len(vals) == 6 else vals[4:7])
            elif key == "vt":
                vals = [float(x) for x in tok[1:3]]
                if len(vals) != 2:
                    raise ValueError
                uvs.append(vals)
            elif key == "f":
                corners = tok[1:]
                if len(corners) != 3:
                    raise InputFileError(path, "a triangle mesh (3 vertices per face)",
                                         f"a face with {len(corners)} vertices at line {lineno} "
                                         "(triangulate the mesh first)")
                vi, ti = [], []
                for c in corners:
                    p = c.split("/")
                    vi.append(_obj_index(p[0], len(verts)))
                    ti.append(_obj_index(p[1], len(uvs)) if len(p) > 1 and p[1] else -1)
                tris.append(vi)
                ftc.append(ti)
        except InputFileError:
            raise
        except (ValueError, IndexError):
            raise InputFileError(path, f"a valid OBJ '{key}' line", f"line {lineno}: {s[:60]!r}") from None
    V = np.array(verts, np.float64).reshape(-1, 3)
    T = np.array(tris, np.int64).reshape(-1, 3)
    colors = None
    if has_col:
        C = np.array(cols, np.float64)
        if C.size and C.max() > 1.0 + 1e-6:  # some writers use 0..255
            C = C / 255.0
        colors = srgb_decode(np.clip(C, 0.0, 1.0))
    texcoords = face_tc = None
    FT = np.array(ftc, np.int64).reshape(-1, 3)
    if uvs and FT.size:
        if np.any(FT < 0):
            raise InputFileError(path, "texture indices on every face corner or none",
                                 "faces with and without 'v/vt' corners")
        texcoords = np.array(uvs, np.float64)
        face_tc = FT
    return Mesh(V, T, colors, texcoords, face_tc)


# ------------------------------------------------------------------ GLB
def _read_glb(path: Path) -> Mesh:
    import trimesh

    try:
        scene = trimesh.load(str(path), process=False, force="scene")
    except Exception as e:  # trimesh raises many kinds of errors on damaged files
        raise InputFileError(path, "a readable glTF binary (.glb)", f"corrupt data ({type(e).__name__}: {e})") from None
    geoms = list(scene.geometry.values()) if hasattr(scene, "geometry") else [scene]
    meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh)]
    if not meshes:
        raise InputFileError(path, "a triangle mesh", "no triangle geometry (points or lines only?)")
    if len(meshes) > 1:
        raise InputFileError(path, "a single mesh", f"{len(meshes)} meshes")
    m = meshes[0]
    # apply the node transform of the one mesh, if any
    try:
        node = scene.graph.geometry_nodes[next(iter(scene.geometry))][0]
        M, _ = scene.graph[node]
    except Exception:
        M = np.eye(4)
    V = np.asarray(m.vertices, np.float64)
    if not np.allclose(M, np.eye(4)):
        V = V @ M[:3, :3].T + M[:3, 3]
    colors = texcoords = None
    vis = m.visual
    if getattr(vis, "kind", None) == "vertex":
        c = np.asarray(vis.vertex_colors)[:, :3].astype(np.float64)
        colors = c / 255.0 if c.max() > 1.0 or np.asarray(vis.vertex_colors).dtype.kind in "iu" else c
    elif getattr(vis, "uv", None) is not None:
        texcoords = np.asarray(vis.uv, np.float64)
    return Mesh(V, np.asarray(m.faces, np.int64), colors, texcoords, None)

