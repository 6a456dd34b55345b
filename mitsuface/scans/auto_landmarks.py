"""3D landmarks of a scan without a landmark file (``--landmarks auto``).

The scan is rendered (orthographic, its texture or vertex colours, soft Lambert shading)
from a ring of directions about its y axis and from above/below; a 2D landmark detector
(:func:`mitsuface.landmarks.detect.get_detector`, MediaPipe or dlib, whichever is installed)
runs on each view, and the view where it finds a face is rendered again looking straight
at it (the direction is taken from the similarity between the model's landmark vertices
and the lifted points).  The 68 detected points are lifted to the surface by ray casting:
an orthographic ray through a pixel hits the triangle the z-buffer shows there, at the
barycentric position of the pixel.  Detected jaw points lie on the silhouette, where
rays graze the surface; they are the least reliable of the 68.
"""
from __future__ import annotations

import numpy as np

from ..data import load_default_model
from ..io.errors import InputFileError
from ..io.scan import sample_texture, scan_vertex_colors
from ..landmarks.detect import NoFaceError, detect_landmarks, get_detector
from ..model.geometry import vertex_normals
from ..model.preview import rasterize
from ..model.rigid import umeyama

__all__ = ["render_view", "lift_points", "scan_landmarks_auto", "view_rotation"]

VIEW_SIZE = 512


def view_rotation(direction) -> np.ndarray:
    """Rotation taking ``direction`` (towards the viewer, scan frame) to +z, keeping +y up as
    far as possible.  (3, 3): view = R @ p."""
    z = np.asarray(direction, np.float64)
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([0.0, 0.0, -np.sign(z[1])])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def render_view(scan, R: np.ndarray, size: int = VIEW_SIZE):
    """Orthographic view of a scan: p_view = R @ p, looking down -z, +y up.

    Returns:
        (image (size, size, 3) linear RGB, tri_id (size, size), bary (size, size, 3),
        (n, 2) the scan vertices' pixel positions).
    """
    V = np.asarray(scan.vertices, np.float64) @ R.T
    lo, hi = V.min(axis=0), V.max(axis=0)
    centre = 0.5 * (lo + hi)
    extent = float(np.max(hi[:2] - lo[:2])) * 1.05
    scale = size / extent
    xy = np.stack([(V[:, 0] - centre[0]) * scale + size / 2, (centre[1] - V[:, 1]) * scale + size / 2], axis=1)
    T = np.asarray(scan.triangles, np.int64)
    tri, bary = rasterize(xy, V[:, 2], T, size, size)
    hit = tri >= 0
    img = np.zeros((size, size, 3), np.float32)
    w = bary[hit].astype(np.float64)
    if scan.texture is not None and scan.texcoords is not None:
        uv = np.einsum("kj,kjc->kc", w, scan.texcoords[scan.face_texcoords[tri[hit]]])
        col = sample_texture(scan.texture, uv)
    else:
        C = scan_vertex_colors(scan)
        col = np.full((hit.sum(), 3), 0.6) if C is None else np.einsum("kj,kjc->kc", w, C[T[tri[hit]]])
    N = vertex_normals(V, T)
    n = np.einsum("kj,kjc->kc", w, N[T[tri[hit]]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    shade = 0.55 + 0.45 * np.abs(n[:, 2])
    img[hit] = (col * shade[:, None]).astype(np.float32)
    img[~hit] = 0.5

    return img, tri, bary, xy


def lift_points(points_px, tri_id, xy, vertices, triangles):
    """Orthographic ray casting: 2D points (k, 2) -> (k, 3) surface points and (k,) bool hit.

    The ray through a point hits the triangle the z-buffer shows at the nearest pixel
    centre; the 3D point has the barycentric coordinates of the 2D point in that triangle.
    """
    P = np.asarray(points_px, np.float64)
    H, W = tri_id.shape
    V = np.asarray(vertices, np.float64)
    T = np.asarray(triangles, np.int64)
    out = np.full((P.shape[0], 3), np.nan)
    ok = np.zeros(P.shape[0], bool)
    for i, (x, y) in enumerate(P):
        best = None
        cx, cy = int(np.clip(np.floor(x), 0, W - 1)), int(np.clip(np.floor(y), 0, H - 1))
        for r in range(0, 6):  # the nearest covered pixel within a few pixels
            ys, xs = np.mgrid[max(cy - r, 0):min(cy + r, H - 1) + 1, max(cx - r, 0):min(cx + r, W - 1) + 1]
            t = tri_id[ys, xs]
            if np.any(t >= 0):
                k = np.argmin(np.where(t >= 0, (xs + 0.5 - x) ** 2 + (ys + 0.5 - y) ** 2, np.inf))
                best = int(t.reshape(-1)[k])
                break
        if best is None:
            continue
        a, b, c = xy[T[best]]
        M = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
        try:
            v, w = np.linalg.solve(M, np.array([x - a[0], y - a[1]]))
        except np.linalg.LinAlgError:
            v = w = 1.0 / 3.0
        bw = np.clip(np.array([1 - v - w, v, w]), 0, 1)
        bw /= bw.sum()
        out[i] = bw @ V[T[best]]
        ok[i] = True
    return out, ok


def _view_and_detect(scan, direction, det):
    """(direction, rotation, image, triangle ids, xy, 2-D landmarks) of the scan seen from
    ``direction``, or None when the detector finds no face there."""
    R = view_rotation(direction)
    img, tri, _, xy = render_view(scan, R)
    try:
        pts = detect_landmarks(img, det, source=scan.source)
    except NoFaceError:
        return None
    return direction, R, img, tri, xy, pts


def scan_landmarks_auto(scan, *, detector: str = "auto", model=None):
    """Detect the 68 iBUG landmarks of a scan in 3D (see the module docstring).

    Returns:
        ((68, 3) landmarks in the scan frame, info dict: view direction, detector, warnings).
    Raises:
        mitsuface.landmarks.detect.DetectorUnavailableError: no detector installed.
        InputFileError: no face found in any view.
    """
    det = get_detector(detector)
    model = model or load_default_model()
    dirs = [np.array([np.sin(a), 0.0, np.cos(a)]) for a in np.deg2rad(np.arange(0, 360, 45))]
    dirs += [np.array([0.0, 1.0, 0.3]), np.array([0.0, -1.0, 0.3])]
    found = None
    for d in dirs:
        found = _view_and_detect(scan, d, det)
        if found is not None:
            break
    if found is None:
        raise InputFileError(scan.source, "a face a landmark detector finds in a rendered view of the scan",
                             "no face in 10 views (give --landmarks FILE)")
    for _ in range(2):  # re-render looking straight at the face
        d, R, img, tri, xy, pts = found
        L, ok = lift_points(pts, tri, xy, scan.vertices, scan.triangles)
        if ok.sum() < 20:
            break
        mean = model.shape.mean.reshape(-1, 3).astype(np.float64)
        sim = umeyama(mean[model.ibug68][ok], L[ok])
        again = _view_and_detect(scan, sim.rotation @ np.array([0.0, 0.0, 1.0]), det)
        if again is None:
            break
        found = again
    d, R, img, tri, xy, pts = found
    L, ok = lift_points(pts, tri, xy, scan.vertices, scan.triangles)
    if not np.all(ok):
        # points off the surface (a jaw point beyond the silhouette): use the model's
        mean = model.shape.mean.reshape(-1, 3).astype(np.float64)
        sim = umeyama(mean[model.ibug68][ok], L[ok])
        L[~ok] = sim.apply(mean[model.ibug68][~ok])
    info = {"detector": type(det).__name__, "view_direction": [float(x) for x in d],
            "lifted": int(ok.sum())}
    return L, info
