"""Placing a morphable face in a Mitsuba 3 scene file (the paper's "combination with other
3D graphics"): studio lighting, an environment map, other objects.

The hook
--------
A scene file for mitsuface is an ordinary Mitsuba 3 XML scene with one shape of id
``face`` whose file name is the parameter ``$face``::

    <shape type="ply" id="face">
        <string name="filename" value="$face"/>
        <transform name="to_world"> ... </transform>      <!-- places the face -->
        <bsdf type="principled">
            <texture type="mesh_attribute" name="base_color">
                <string name="name" value="vertex_color"/>
            </texture>
        </bsdf>
    </shape>

mitsuface writes that PLY before loading the scene:

* vertices in **metres** in the **model frame** (x to the subject's left, y up, z out of
  the face; the origin is the model's, for the default ICT model inside the head), so
  the shape's own ``to_world`` places, turns and scales the face;
* triangles wound counter-clockwise seen from outside (normals point out of the face);
* per-vertex colours = the model's **linear** albedo in [0, 1], which Mitsuba's PLY
  loader exposes as the mesh attribute ``vertex_color`` (float properties, written with
  Mitsuba's own ``Mesh.write_ply``; 8-bit sRGB PLY colours, as
  :func:`mitsuface.io.mesh.save_mesh` writes them for viewers, would arrive unscaled).

The scene may also use ``$spp``, ``$width`` and ``$height`` (declare them with
``<default name="spp" value="64"/>`` etc.); they are passed only when the file refers to
them, as Mitsuba rejects unused parameters.  Scenes shipped with mitsuface are in
``scenes/`` (``studio.xml``, ``envmap.xml``, ``objects.xml``).

Usage::

    choose_variant()
    images = render_in_scene(model, params, "scenes/studio.xml", spp=64, width=256, height=256)
    views = render_in_scene(model, "face.ply", "scenes/envmap.xml", spp=32, turntable=8)
"""
from __future__ import annotations

import math
import re
import tempfile
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

from ..io.errors import InputFileError
from ..io.mesh import load_mesh
from ..model.morphable import MorphableModel
from ..params import RenderParameters
from .scene_parts import MM

__all__ = ["render_in_scene", "load_face_scene", "write_face_ply", "add_eyeballs", "eyeball_mesh", "FACE_ID",
           "mouth_cavity_mesh", "add_mouth_cavity", "teeth_mesh", "add_teeth", "head_extras",
           "SCENE_PARAMETERS"]

FACE_ID = "face"
"""Id of the hook shape."""
SCENE_PARAMETERS = ("face", "spp", "width", "height")
"""The ``$`` parameters mitsuface passes to a scene file (``face`` is required)."""


def write_face_ply(path, vertices_m: np.ndarray, triangles: np.ndarray, colors_linear: np.ndarray) -> Path:
    """Write the hook PLY: (n, 3) vertices (metres, model frame), (F, 3) triangles and
    (n, 3) linear RGB albedo in [0, 1] as the float attribute ``vertex_color``."""
    V = np.ascontiguousarray(vertices_m, np.float32).reshape(-1, 3)
    T = np.ascontiguousarray(triangles, np.uint32).reshape(-1, 3)
    C = np.clip(np.ascontiguousarray(colors_linear, np.float32).reshape(-1, 3), 0.0, 1.0)
    if C.shape != V.shape:
        raise ValueError(f"colours must be {V.shape}, got {C.shape}")
    mesh = mi.Mesh(FACE_ID, V.shape[0], T.shape[0], has_vertex_normals=False)
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float(V.reshape(-1))
    p["faces"] = mi.UInt32(T.reshape(-1))
    mesh.add_attribute("vertex_color", 3, mi.Float(C.reshape(-1)))
    p.update()
    path = Path(path)
    mesh.write_ply(str(path))
    return path


EYE_SCLERA = (0.62, 0.58, 0.55)
EYE_IRIS = (0.09, 0.045, 0.022)
EYE_PUPIL = (0.008, 0.008, 0.008)


def eyeball_mesh(center_mm, radius_mm: float, *, n_rings: int = 20, n_segments: int = 28,
                 iris_radius_mm: float = 5.8, pupil_radius_mm: float = 2.0):
    """A UV sphere looking along +z (model frame) with sclera, iris and pupil as vertex
    colours: ((n, 3) vertices mm, (F, 3) triangles, (n, 3) linear colours).  The rings
    crowd towards the front, where the iris needs the resolution."""
    th = np.pi * (np.arange(1, n_rings) / n_rings) ** 1.4  # polar angle from +z
    ph = 2.0 * np.pi * np.arange(n_segments) / n_segments
    T_, P_ = np.meshgrid(th, ph, indexing="ij")
    ring = np.stack([np.sin(T_) * np.cos(P_), np.sin(T_) * np.sin(P_), np.cos(T_)], -1).reshape(-1, 3)
    dirs = np.concatenate([[[0.0, 0.0, 1.0]], ring, [[0.0, 0.0, -1.0]]])
    V = np.asarray(center_mm, np.float64) + radius_mm * dirs
    tris = []
    m = n_segments
    for j in range(m):  # front cap (counter-clockwise seen from outside)
        tris.append([0, 1 + j, 1 + (j + 1) % m])
    for i in range(n_rings - 2):
        for j in range(m):
            a, b = 1 + i * m + j, 1 + i * m + (j + 1) % m
            c, d = a + m, b + m
            tris += [[a, c, b], [b, c, d]]
    last, base = len(dirs) - 1, 1 + (n_rings - 2) * m
    for j in range(m):
        tris.append([last, base + (j + 1) % m, base + j])
    off_axis = radius_mm * np.sqrt(np.clip(1.0 - dirs[:, 2] ** 2, 0.0, 1.0)) * (dirs[:, 2] > 0) + \
        radius_mm * (dirs[:, 2] <= 0)  # distance from the gaze axis (front half only)
    t_iris = np.clip((off_axis - iris_radius_mm) / 0.8 + 0.5, 0.0, 1.0)[:, None]
    t_pupil = np.clip((off_axis - pupil_radius_mm) / 0.5 + 0.5, 0.0, 1.0)[:, None]
    C = t_iris * np.array(EYE_SCLERA) + (1.0 - t_iris) * (t_pupil * np.array(EYE_IRIS) +
                                                           (1.0 - t_pupil) * np.array(EYE_PUPIL))
    return V, np.asarray(tris, np.int64), C


def add_eyeballs(model: MorphableModel, V_mm, T, C):
    """Append eyeballs behind the eye openings (iBUG-68 landmarks 36-41 and 42-47), sized
    from the eye-corner distance (radius 0.47 x), their front 1.5 mm behind the lids.
    Models without iBUG-68 landmarks are returned unchanged."""
    if not model.has_ibug68:
        return V_mm, T, C
    L = V_mm[model.ibug68]
    Vs, Ts, Cs = [V_mm], [T], [C]
    n = V_mm.shape[0]
    for first in (36, 42):
        eye = L[first:first + 6]
        width = float(np.linalg.norm(L[first] - L[first + 3]))
        r = 0.47 * width
        centre = eye.mean(axis=0) - np.array([0.0, 0.0, 1.5 + r])
        v, t, c = eyeball_mesh(centre, r, iris_radius_mm=0.22 * width, pupil_radius_mm=0.08 * width)
        Vs.append(v)
        Ts.append(t + n)
        Cs.append(c)
        n += v.shape[0]
    return np.concatenate(Vs), np.concatenate(Ts), np.concatenate(Cs)


MOUTH_INTERIOR = (0.012, 0.004, 0.004)
"""Linear albedo of the mouth cavity (a dark, slightly red interior)."""


def _mouth_frame(L: np.ndarray):
    """Centre, width (corner to corner) and axes of the mouth from the inner lip points 60-67:
    x from corner 60 to corner 64, z towards the front (+z made orthogonal to x), y up."""
    centre = L.mean(axis=0)
    width = float(np.linalg.norm(L[0] - L[4]))
    x_axis = (L[4] - L[0]) / max(width, 1e-9)
    z_axis = np.array([0.0, 0.0, 1.0]) - x_axis * x_axis[2]
    z_axis /= np.linalg.norm(z_axis)
    return centre, width, x_axis, np.cross(z_axis, x_axis), z_axis


def mouth_cavity_mesh(inner_lips_mm: np.ndarray, *, depth_mm: float | None = None, n_rings: int = 10,
                      n_segments: int = 24):
    """A dark half-ellipsoid bag behind the inner lip line, open towards the lips.

    Args:
        inner_lips_mm: (8, 3) iBUG-68 points 60-67 of the fitted face (model frame, with its
            expression): the cavity's rim is an ellipse through the lip corners, its height
            the lip opening (at least 2 mm, so a closed mouth still hides the seam), set
            1 mm behind the lip line; it reaches ``depth_mm`` (default 0.9 x the mouth
            width) into the head.
    Returns:
        ((n, 3) vertices mm, (F, 3) triangles facing inwards -- seen from the front one
        looks into the bag --, (n, 3) linear colours).
    """
    L = np.asarray(inner_lips_mm, np.float64)
    centre, width, x_axis, y_axis, z_axis = _mouth_frame(L)
    opening = float(np.linalg.norm(L[2] - L[6]))
    a = 0.5 * width + 1.0
    b = max(0.5 * opening + 1.0, 2.0)
    depth = 0.9 * width if depth_mm is None else float(depth_mm)
    th = 0.5 * np.pi * np.arange(0, n_rings + 1) / n_rings  # 0 at the rim, pi/2 at the back
    ph = 2.0 * np.pi * np.arange(n_segments) / n_segments
    T_, P_ = np.meshgrid(th[:-1], ph, indexing="ij")
    rim = centre - 1.0 * z_axis
    pts = (rim + (a * np.cos(T_) * np.cos(P_))[..., None] * x_axis + (b * np.cos(T_) * np.sin(P_))[..., None] * y_axis
           - (depth * np.sin(T_))[..., None] * z_axis).reshape(-1, 3)
    V = np.concatenate([pts, [rim - depth * z_axis]])
    tris = []
    m = n_segments
    for i in range(n_rings - 1):
        for j in range(m):
            q, r = i * m + j, i * m + (j + 1) % m
            tris += [[q, q + m, r], [r, q + m, r + m]]
    tip, base = V.shape[0] - 1, (n_rings - 1) * m
    for j in range(m):
        tris.append([base + j, tip, base + (j + 1) % m])
    T = np.asarray(tris, np.int64)
    # orient so that the normals point into the bag (towards its axis), i.e. a camera in
    # front of the face sees the inside
    n = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
    inward = (rim - 0.5 * depth * z_axis) - V[T].mean(axis=1)
    if np.mean(np.einsum("ij,ij->i", n, inward) > 0) < 0.5:
        T = T[:, ::-1]
    return V, T, np.tile(np.asarray(MOUTH_INTERIOR), (V.shape[0], 1))


def add_mouth_cavity(model: MorphableModel, V_mm, T, C):
    """Append a dark mouth cavity behind the inner lips (iBUG-68 points 60-67), placed from
    the fitted shape and expression (see :func:`mouth_cavity_mesh`).  Models without
    iBUG-68 landmarks are returned unchanged."""
    if not model.has_ibug68:
        return V_mm, T, C
    v, t, c = mouth_cavity_mesh(np.asarray(V_mm)[model.ibug68][60:68])
    n = V_mm.shape[0]
    return np.concatenate([V_mm, v]), np.concatenate([T, t + n]), np.concatenate([C, c])


TOOTH_ENAMEL = (0.44, 0.40, 0.33)
"""Linear albedo of the teeth; their gaps and the gum line are darker (:func:`teeth_mesh`)."""
TOOTH_GAP = (0.16, 0.13, 0.10)
GUM = (0.33, 0.10, 0.09)
_UPPER_TEETH_MM = (8.5, 6.5, 7.5, 7.0, 7.0, 9.0)  # central incisor to first molar, along the arch
_LOWER_TEETH_MM = (5.5, 6.0, 7.0, 7.0, 7.0, 10.0)


def _tooth_row(centre, x_axis, y_axis, z_axis, *, half_width, arch_depth, front, top, bottom, widths,
               thickness: float = 6.0, n_arch: int = 96):
    """One row of teeth along a parabolic arch (see :func:`teeth_mesh`): a band whose profile
    runs down the front from the gum side ``top`` to the biting edge ``bottom``, across the
    edge and back up behind; the gum side is hidden inside the lips and left open."""
    s = np.linspace(-1.0, 1.0, n_arch)
    x = s * half_width
    z = front - arch_depth * s ** 2
    # along-arch distance from the midline, for the gaps between the teeth
    dz = np.gradient(z, x)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(z)))])
    arc = np.abs(arc - np.interp(0.0, x, arc))
    bounds = np.concatenate([[0.0], np.cumsum(widths)])
    gap = np.min(np.abs(arc[:, None] - bounds[None, 1:]), axis=1) < 0.45
    gap |= arc < 0.3  # the midline
    # the inward horizontal normal of the arch at each sample (towards the tongue)
    back = np.stack([dz, -np.ones_like(dz)], 1)
    back /= np.linalg.norm(back, axis=1, keepdims=True)
    # cross-section: front face from the gum edge to the biting edge, then the back face
    heights = np.array([top, top + 0.25 * (bottom - top), bottom, bottom, top])
    depths = np.array([0.0, 0.0, 0.0, thickness, thickness])
    k = len(heights)
    P = (centre + (x[:, None, None] + back[:, None, 0:1] * depths[None, :, None]) * x_axis
         + heights[None, :, None] * y_axis
         + (z[:, None, None] + back[:, None, 1:2] * depths[None, :, None]) * z_axis)
    V = P.reshape(-1, 3)
    C = np.tile(np.asarray(TOOTH_ENAMEL, np.float64), (V.shape[0], 1)).reshape(n_arch, k, 3)
    C[gap] = TOOTH_GAP
    C[:, 0] = GUM
    C[:, 4] = GUM
    tris = []
    for i in range(n_arch - 1):
        for j in range(k - 1):
            a, b, c, d = i * k + j, i * k + j + 1, (i + 1) * k + j, (i + 1) * k + j + 1
            tris += [[a, b, c], [c, b, d]]
    T = np.asarray(tris, np.int64)
    # going down the profile (top > bottom) and along +x, the front faces +z_axis (the
    # lips) and the back -z_axis: outwards; a row built upwards is flipped to match
    if top < bottom:
        T = T[:, ::-1]
    return V, T, C.reshape(-1, 3)


def teeth_mesh(inner_lips_mm: np.ndarray):
    """Upper and lower teeth behind the inner lip line, placed from the fitted lips.

    The rows follow a parabolic arch (half-width 0.42 x the mouth width, 0.55 x that deep)
    whose front lies 2.5 mm behind the inner lips; the lower row sits 1.5 mm behind the
    upper one (overjet).  The upper row hangs from behind the upper lip and shows at most
    10 mm below it, about two thirds of the opening; the lower row shows about a quarter.
    A closed mouth hides both.  Tooth gaps (incisor to molar widths) and the gum line are
    darker vertex colours.

    Args:
        inner_lips_mm: (8, 3) iBUG-68 points 60-67 of the fitted face (model frame).
    Returns:
        ((n, 3) vertices mm, (F, 3) triangles facing out of the teeth, (n, 3) linear colours).
    """
    L = np.asarray(inner_lips_mm, np.float64)
    centre, width, x_axis, y_axis, z_axis = _mouth_frame(L)
    y_up = float((L[2] - centre) @ y_axis)
    y_lo = float((L[6] - centre) @ y_axis)
    opening = max(y_up - y_lo, 0.0)
    z_lips = float(min((L[2] - centre) @ z_axis, (L[6] - centre) @ z_axis))
    half = 0.42 * width
    edge_up = y_up - min(0.65 * opening, 10.0)
    edge_lo = min(y_lo + min(0.25 * opening, 6.0), edge_up - 0.5)
    Vu, Tu, Cu = _tooth_row(centre, x_axis, y_axis, z_axis, half_width=half, arch_depth=0.55 * half,
                            front=z_lips - 2.5, top=y_up + 4.0, bottom=edge_up, widths=_UPPER_TEETH_MM)
    Vl, Tl, Cl = _tooth_row(centre, x_axis, y_axis, z_axis, half_width=0.92 * half, arch_depth=0.5 * half,
                            front=z_lips - 4.0, top=y_lo - 4.0, bottom=edge_lo, widths=_LOWER_TEETH_MM)
    return np.concatenate([Vu, Vl]), np.concatenate([Tu, Tl + Vu.shape[0]]), np.concatenate([Cu, Cl])


def add_teeth(model: MorphableModel, V_mm, T, C):
    """Append the teeth (:func:`teeth_mesh`) behind the fitted face's inner lips.  Models
    without iBUG-68 landmarks are returned unchanged."""
    if not model.has_ibug68:
        return V_mm, T, C
    v, t, c = teeth_mesh(np.asarray(V_mm)[model.ibug68][60:68])
    n = V_mm.shape[0]
    return np.concatenate([V_mm, v]), np.concatenate([T, t + n]), np.concatenate([C, c])


def head_extras(model: MorphableModel, V_mm) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The eyeballs, the mouth cavity and the teeth of the face with vertices ``V_mm``
    (model frame, mm), as one mesh of their own: ((k, 3) vertices mm, (F, 3) triangles
    indexing them, (k, 3) linear default colours, (k,) part per vertex: 0 the right eye
    (iBUG 36-41), 1 the left eye (42-47), 2 the mouth cavity, 3 the teeth (both behind the
    inner lips, 60-67)).  Its vertex
    count and order depend only on the model, so colours made for one face
    (:mod:`mitsuface.texture.extras`) fit any edit of it.  Models without iBUG-68
    landmarks have none (k = 0)."""
    V = np.asarray(V_mm, np.float64)
    n = V.shape[0]
    if not model.has_ibug68:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3)), np.zeros(0, np.int64)
    Ve, Te, Ce = add_eyeballs(model, V, np.zeros((0, 3), np.int64), np.zeros((n, 3)))
    n_eye = (Ve.shape[0] - n) // 2
    Ve, Te, Ce = add_mouth_cavity(model, Ve, Te, Ce)
    n_cavity = Ve.shape[0] - n - 2 * n_eye
    Ve, Te, Ce = add_teeth(model, Ve, Te, Ce)
    k = Ve.shape[0] - n
    part = np.full(k, 3, np.int64)
    part[:n_eye], part[n_eye:2 * n_eye], part[2 * n_eye:2 * n_eye + n_cavity] = 0, 1, 2
    return Ve[n:], np.asarray(Te, np.int64) - n, Ce[n:], part


def _face_geometry(model: MorphableModel | None, face, eyes: bool = False):
    """(vertices mm, triangles, linear colours) of the face to place."""
    if isinstance(face, RenderParameters):
        if model is None:
            raise ValueError("render parameters need the model they belong to")
        c = face.coefficients
        V, T, C = (np.asarray(model.vertices(c), np.float64), np.asarray(model.triangles),
                   np.asarray(model.colors(c), np.float64))
        if not eyes:
            return V, T, C
        Vx, Tx, Cx, _ = head_extras(model, V)
        return np.concatenate([V, Vx]), np.concatenate([T, Tx + V.shape[0]]), np.concatenate([C, Cx])
    mesh = load_mesh(face)  # raises InputFileError for a missing or bad file
    colors = mesh.colors
    if colors is None:
        colors = np.full(mesh.vertices.shape, 0.5)
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.triangles), np.asarray(colors, np.float64)


def _error_line(e: Exception) -> str:
    msg = str(e).strip()
    # Mitsuba prefixes "[parser.cpp:NNN] "; keep the message, drop the source location
    msg = re.sub(r"\[[A-Za-z_]+\.(cpp|h):\d+\]\s*", "", msg)
    return " ".join(msg.split())[:500]


def load_face_scene(scene_path, face_ply, *, spp: int | None = None, width: int | None = None,
                    height: int | None = None) -> mi.Scene:
    """Load a scene file with its ``$face`` hook pointing at ``face_ply``.

    Raises:
        InputFileError: the file is missing, is not a valid Mitsuba 3 scene, or has no
            hook shape (id ``face``, filename ``$face``).
    """
    scene_path = Path(scene_path)
    if not scene_path.is_file():
        raise InputFileError(scene_path, "a Mitsuba 3 scene file (XML)", "no such file")
    try:
        text = scene_path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputFileError(scene_path, "a Mitsuba 3 scene file (XML text)", f"unreadable ({e})") from None
    used = set(re.findall(r"\$([A-Za-z_]\w*)", text))
    if "face" not in used:
        raise InputFileError(scene_path, f'a scene with the mitsuface hook <shape type="ply" id="{FACE_ID}"> '
                             'whose filename is "$face"', "no $face parameter in the file")
    values = {"face": str(face_ply), "spp": spp, "width": width, "height": height}
    kwargs = {k: str(int(v)) if k != "face" else v for k, v in values.items() if v is not None and k in used}
    try:
        # optimize=False: Mitsuba 3.9's scene optimisation (merging objects) puts the
        # emitters in a varying order (seen in 1 load of 16), so that a fixed seed would
        # sample other lights and not reproduce the image; without it the order is the file's
        scene = mi.load_file(str(scene_path), optimize=False, **kwargs)
    except Exception as e:  # Mitsuba raises RuntimeError for XML syntax and scene errors
        raise InputFileError(scene_path, "a valid Mitsuba 3 scene", _error_line(e)) from None
    if not any(s.id() == FACE_ID for s in scene.shapes()):
        raise InputFileError(scene_path, f'a shape with id="{FACE_ID}" loading "$face"',
                             f"shapes {sorted(s.id() for s in scene.shapes())}")
    return scene


def _rotation_y(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def render_in_scene(model: MorphableModel | None, params, scene_path, *, spp: int = 64,
                    width: int | None = None, height: int | None = None, turntable: int = 0,
                    seed: int = 0, eyes: bool = True) -> list[np.ndarray]:
    """Render a face placed in a scene file (see the module docstring for the hook).

    Args:
        model: the morphable model (may be ``None`` when ``params`` is a mesh file).
        params: :class:`~mitsuface.params.RenderParameters` (only its coefficients are
            used: the scene's camera, lights and the hook's ``to_world`` replace the
            pose, camera, illumination and colour transform), or the path of a mesh file
            (PLY/OBJ/GLB in millimetres, model frame, with optional colours).
        scene_path: the Mitsuba 3 XML scene.
        spp: samples per pixel (also passed as ``$spp`` when the file uses it).
        width, height: image size as ``$width`` / ``$height`` (``None``: the file's).
        turntable: 0 for the one view as placed; N > 0 for N views turning the face about
            its vertical (model y) axis through the model origin, 360 / N degrees apart,
            the first as placed.
        seed: the sampler seed (view i uses ``seed + i``).
        eyes: add eyeballs (sclera, iris and pupil as vertex colours, part of the face's
            mesh) behind the eye openings of models with iBUG-68 landmarks, whose masks
            (ICT, BFM) are open there, and a dark mouth cavity behind the lips; see
            :func:`add_eyeballs` and :func:`add_mouth_cavity`.  Ignored for mesh files.
    Returns:
        A list of (H, W, 3) float32 linear RGB images (1 or ``turntable`` of them).
    Raises:
        InputFileError: missing/invalid scene file, no hook shape, or a bad mesh file.
    """
    if turntable < 0:
        raise ValueError(f"turntable must be >= 0, got {turntable}")
    V_mm, T, C = _face_geometry(model, params, eyes)
    V = V_mm * MM
    with tempfile.TemporaryDirectory(prefix="mitsuface-scene-") as tmp:
        ply = write_face_ply(Path(tmp) / "face.ply", V, T, C)
        scene = load_face_scene(scene_path, ply, spp=spp, width=width, height=height)
    sp = mi.traverse(scene)
    key = f"{FACE_ID}.vertex_positions"
    world = np.asarray(sp[key].numpy(), np.float64).reshape(-1, 3)
    if world.shape[0] != V.shape[0]:  # (a hook that ignores $face, e.g. a fixed file name)
        raise InputFileError(scene_path, f'the shape id="{FACE_ID}" loaded from "$face"',
                             f"a shape with {world.shape[0]} vertices, not the face's {V.shape[0]}")
    # the hook's to_world, recovered exactly from the loaded (transformed) vertices
    Vh = np.concatenate([V, np.ones((V.shape[0], 1))], axis=1)
    A, *_ = np.linalg.lstsq(Vh, world, rcond=None)  # world = Vh @ A, A (4, 3)
    images = []
    n_views = max(1, turntable)
    for i in range(n_views):
        if i > 0:
            Vr = V @ _rotation_y(2.0 * math.pi * i / n_views).T
            moved = np.concatenate([Vr, np.ones((V.shape[0], 1))], axis=1) @ A
            sp[key] = mi.Float(moved.astype(np.float32).reshape(-1))
            sp.update()
        with dr.suspend_grad():
            img = mi.render(scene, spp=int(spp), seed=int(seed) + i)
        a = np.asarray(img.numpy(), np.float32)
        images.append(np.ascontiguousarray(a[..., :3]))
    return images
