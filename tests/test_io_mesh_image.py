"""Meshes (PLY/OBJ/GLB), images (PNG/JPEG/EXR) and iBUG .pts landmarks: round trips and errors."""
from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from conftest import shared_file
from PIL import Image

from mitsuface.io import InputFileError
from mitsuface.io.image import atomic_output, read_exr, read_image, srgb_decode, srgb_encode, write_exr, write_png
from mitsuface.io.landmarks import read_pts, write_pts
from mitsuface.io.mesh import load_mesh, orient_outward, save_mesh

HALF_STEP = 0.5 / 255 + 1e-6


@pytest.fixture(scope="module")
def face(tiny_model):
    rng = np.random.default_rng(1)
    c = tiny_model.mean_coefficients().replace(shape=rng.standard_normal(6), color=rng.standard_normal(4))
    return tiny_model.vertices(c), tiny_model.triangles, tiny_model.colors(c)


# ---------------------------------------------------------------- meshes
@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_mesh_round_trip_with_colours(tmp_path, face, suffix):
    V, T, C = face
    p = save_mesh(tmp_path / f"face{suffix}", V, T, C)
    m = load_mesh(p)
    np.testing.assert_allclose(m.vertices, V, atol=1e-4)
    np.testing.assert_array_equal(m.triangles, T)
    if suffix == ".glb":  # glTF COLOR_0 is linear: 8-bit quantisation in linear space
        assert np.abs(m.colors - C).max() <= HALF_STEP
    else:  # sRGB-encoded in the file: 8-bit quantisation in sRGB space
        assert np.abs(srgb_encode(m.colors) - srgb_encode(C)).max() <= (HALF_STEP if suffix == ".ply" else 1e-5)


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_mesh_without_colours(tmp_path, face, suffix):
    V, T, _ = face
    m = load_mesh(save_mesh(tmp_path / f"plain{suffix}", V, T))
    assert m.colors is None and m.vertices.shape == V.shape


def test_obj_with_seam_uvs_and_texture(tmp_path, face):
    V, T, C = face
    rng = np.random.default_rng(2)
    uv = rng.uniform(0, 1, (3 * len(T), 2))  # every corner its own UV: seams everywhere
    ft = np.arange(3 * len(T)).reshape(-1, 3)
    tex = rng.uniform(0, 1, (48, 64, 3)).astype(np.float32)
    p = save_mesh(tmp_path / "tex.obj", V, T, C, texcoords=uv, face_texcoords=ft, texture=tex)
    m = load_mesh(p)
    assert m.n_vertices == len(V)  # no duplicated vertices in OBJ
    np.testing.assert_allclose(m.texcoords[m.face_texcoords], uv[ft], atol=1e-6)
    mtl = (tmp_path / "tex.mtl").read_text()
    assert "map_Kd tex.png" in mtl and "mtllib tex.mtl" in p.read_text()
    back = read_image(tmp_path / "tex.png")
    assert np.abs(srgb_encode(back) - srgb_encode(tex)).max() <= HALF_STEP


@pytest.mark.parametrize("suffix", [".ply", ".glb"])
def test_uvs_in_ply_and_glb(tmp_path, face, suffix):
    V, T, _ = face
    uv = (V[:, :2] - V[:, :2].min(0)) / np.ptp(V[:, :2], axis=0)
    m = load_mesh(save_mesh(tmp_path / f"uv{suffix}", V, T, texcoords=uv))
    np.testing.assert_allclose(m.texcoords[m.face_texcoords], uv[T], atol=1e-6)
    # per-corner UVs: GLB splits vertices at the seams, PLY keeps them
    ft = np.arange(3 * len(T)).reshape(-1, 3)
    uv2 = uv[T].reshape(-1, 2)
    m2 = load_mesh(save_mesh(tmp_path / f"uv2{suffix}", V, T, texcoords=uv2, face_texcoords=ft))
    np.testing.assert_allclose(m2.texcoords[m2.face_texcoords], uv2[ft], atol=1e-6)
    if suffix == ".ply":
        assert m2.n_vertices == len(V)


def test_failed_write_keeps_old_file(tmp_path, face):
    V, T, C = face
    p = save_mesh(tmp_path / "face.ply", V, T, C)
    before = p.read_bytes()
    bad = V.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        save_mesh(p, bad, T, C)
    with pytest.raises(ValueError, match="triangle indices"):
        save_mesh(p, V, T + 1000, C)
    assert p.read_bytes() == before
    # a failure in the middle of writing leaves the destination and no temporary file
    with pytest.raises(RuntimeError):
        with atomic_output(p, ".ply") as tmp:
            tmp.write_bytes(b"partial")
            raise RuntimeError("disk full")
    assert p.read_bytes() == before
    assert sorted(q.name for q in tmp_path.iterdir()) == ["face.ply"]


def test_mesh_read_errors(tmp_path, face):
    V, T, C = face
    with pytest.raises(InputFileError, match="no such file"):
        load_mesh(tmp_path / "absent.ply")
    good = save_mesh(tmp_path / "good.ply", V, T, C).read_bytes()
    cut = tmp_path / "cut.ply"
    cut.write_bytes(good[: len(good) - 100])
    with pytest.raises(InputFileError, match="truncated"):
        load_mesh(cut)
    quads = tmp_path / "quads.obj"
    quads.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    with pytest.raises(InputFileError, match="triangulate"):
        load_mesh(quads)
    quad_ply = tmp_path / "quads.ply"
    quad_ply.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
                        "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                        "0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    with pytest.raises(InputFileError, match="4 vertices"):
        load_mesh(quad_ply)
    cloud = tmp_path / "cloud.ply"
    cloud.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                     "property float z\nend_header\n0 0 0\n1 0 0\n")
    with pytest.raises(InputFileError, match="no faces"):
        load_mesh(cloud)
    junk = tmp_path / "junk.obj"
    junk.write_text("v 0 0 zero\n")
    with pytest.raises(InputFileError, match="line 1"):
        load_mesh(junk)
    glb = tmp_path / "junk.glb"
    glb.write_bytes(b"glTF" + bytes(40))
    with pytest.raises(InputFileError):
        load_mesh(glb)
    notply = tmp_path / "image.ply"
    notply.write_bytes(b"\x89PNG\r\n\x1a\n")
    with pytest.raises(InputFileError, match="PLY"):
        load_mesh(notply)


def test_ascii_ply_with_colours(tmp_path):
    p = tmp_path / "tri.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                 "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
                 "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
                 "0 0 0 255 0 0\n1 0 0 0 128 0\n0 1 0 0 0 0\n3 0 1 2\n")
    m = load_mesh(p)
    np.testing.assert_array_equal(m.triangles, [[0, 1, 2]])
    np.testing.assert_allclose(m.colors[:, :2], [[1, 0], [0, 0.2158605], [0, 0]], atol=1e-6)


def test_orient_outward(face):
    V, T, _ = face
    assert orient_outward(V, T)[1] is False
    t, flipped = orient_outward(V, T[:, [0, 2, 1]])
    assert flipped and np.array_equal(t, T)


# ---------------------------------------------------------------- images
def _png16_rgb(path, h=40, w=40):
    """A 16-bit RGB PNG written by hand (Pillow cannot write one)."""
    raw = b"".join(b"\0" + bytes(6 * w) for _ in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 16, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw))
                     + chunk(b"IEND", b""))
    return path


def test_png_srgb_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 1, (40, 50, 3)).astype(np.float32)
    img[0, 0] = srgb_decode(np.array([128 / 255] * 3))  # exactly sRGB 128
    p = write_png(tmp_path / "a.png", img)
    back = read_image(p)
    assert back.dtype == np.float32 and back.shape == (40, 50, 3)
    assert np.abs(srgb_encode(back) - srgb_encode(img)).max() <= HALF_STEP
    np.testing.assert_allclose(back[0, 0], 0.2158605, atol=1e-6)  # the sRGB decode of 128/255
    with Image.open(p) as im:
        assert im.getpixel((0, 0)) == (128, 128, 128)


def test_image_read_errors(tmp_path):
    Image.new("L", (40, 40), 100).save(tmp_path / "grey.png")
    with pytest.raises(InputFileError, match="grey"):
        read_image(tmp_path / "grey.png")
    g = read_image(tmp_path / "grey.png", allow_grey=True)
    assert g.shape == (40, 40, 3) and np.all(g[..., 0] == g[..., 2])
    Image.new("I;16", (40, 40), 1000).save(tmp_path / "grey16.png")
    with pytest.raises(InputFileError, match="16-bit"):
        read_image(tmp_path / "grey16.png")
    with pytest.raises(InputFileError, match="16-bit.*convert it to 8-bit"):
        read_image(_png16_rgb(tmp_path / "rgb16.png"))
    Image.new("RGBA", (40, 40), (1, 2, 3, 100)).save(tmp_path / "rgba.png")
    with pytest.raises(InputFileError, match="drop the alpha channel"):
        read_image(tmp_path / "rgba.png")
    Image.new("LA", (40, 40)).save(tmp_path / "la.png")
    with pytest.raises(InputFileError, match="drop the alpha channel"):
        read_image(tmp_path / "la.png")
    Image.new("RGB", (16, 40)).save(tmp_path / "tiny.png")
    with pytest.raises(InputFileError, match="too small"):
        read_image(tmp_path / "tiny.png")
    Image.new("L", (8193, 33)).convert("RGB").save(tmp_path / "huge.png")
    with pytest.raises(InputFileError, match="at most 8192"):
        read_image(tmp_path / "huge.png")
    Image.new("RGB", (40, 40), (10, 200, 30)).save(tmp_path / "ok.jpg", quality=95)
    data = (tmp_path / "ok.jpg").read_bytes()
    (tmp_path / "corrupt.jpg").write_bytes(data[:200])
    with pytest.raises(InputFileError, match="corrupt"):
        read_image(tmp_path / "corrupt.jpg")
    (tmp_path / "noise.png").write_bytes(b"this is not an image" * 10)
    with pytest.raises(InputFileError, match="corrupt"):
        read_image(tmp_path / "noise.png")
    with pytest.raises(InputFileError, match="no such file"):
        read_image(tmp_path / "absent.png")


def test_palette_and_jpeg_read(tmp_path):
    Image.new("RGB", (40, 40), (200, 100, 50)).convert("P", palette=Image.Palette.ADAPTIVE).save(
        tmp_path / "pal.png")
    img = read_image(tmp_path / "pal.png")
    np.testing.assert_allclose(srgb_encode(img[5, 5]) * 255, [200, 100, 50], atol=2)
    Image.new("RGB", (40, 40), (200, 100, 50)).save(tmp_path / "a.jpg", quality=95)
    img = read_image(tmp_path / "a.jpg")
    np.testing.assert_allclose(srgb_encode(img[5, 5]) * 255, [200, 100, 50], atol=3)


def test_exr_round_trip_with_extra_channels(tmp_path):
    rng = np.random.default_rng(5)
    H, W = 36, 40
    rgb = rng.uniform(0, 4, (H, W, 3)).astype(np.float32)  # HDR values survive
    extra = {"albedo": rng.uniform(0, 1, (H, W, 3)), "normals": rng.normal(size=(H, W, 3)),
             "depth": rng.uniform(100, 900, (H, W)), "mask": (rng.uniform(size=(H, W)) > 0.5).astype(float)}
    p = write_exr(tmp_path / "r.exr", rgb, extra)
    back = read_exr(p)
    assert set(back) == {"rgb", "albedo", "normals", "depth", "mask"}
    np.testing.assert_array_equal(back["rgb"], rgb)
    for k, v in extra.items():
        assert back[k].dtype == np.float32
        np.testing.assert_array_equal(back[k], np.asarray(v, np.float32))
    np.testing.assert_array_equal(read_image(p), rgb)
    with pytest.raises(ValueError, match="albedo"):
        write_exr(tmp_path / "bad.exr", rgb, {"albedo": np.zeros((H, W + 1, 3))})
    (tmp_path / "fake.exr").write_bytes(b"not an exr")
    with pytest.raises(InputFileError):
        read_exr(tmp_path / "fake.exr")


# ---------------------------------------------------------------- landmarks
def test_read_einstein_pts(tmp_path):
    p = shared_file("images/einstein.pts")
    pts = read_pts(p)
    assert pts.shape == (68, 2) and pts.dtype == np.float64
    np.testing.assert_allclose(pts[0], [357.417253 - 0.5, 308.455774 - 0.5])
    q = write_pts(tmp_path / "copy.pts", pts)
    np.testing.assert_allclose(read_pts(q), pts, atol=1e-9)
    assert q.read_text().splitlines()[3] == "357.417253 308.455774"


def test_pts_errors(tmp_path):
    i = np.arange(68, dtype=float)
    pts = np.stack([3.0 * i, 5.0 * ((i * i) % 17)], axis=1)  # spread over an area, not on a line
    good = write_pts(tmp_path / "good.pts", pts).read_text().splitlines()
    with pytest.raises(InputFileError, match="no such file"):
        read_pts(tmp_path / "absent.pts")
    short = tmp_path / "short.pts"
    short.write_text("\n".join(good[:-2] + ["}"]) + "\n")  # 67 points, header says 68
    with pytest.raises(InputFileError, match="67 points.*header says 68"):
        read_pts(short)
    few = write_pts(tmp_path / "five.pts", pts[:5])
    with pytest.raises(InputFileError, match="expected 68 points, found 5"):
        read_pts(few)
    assert read_pts(few, expected=None).shape == (5, 2)
    words = tmp_path / "words.pts"
    words.write_text("\n".join(good[:5] + ["12.0 abc"] + good[6:]) + "\n")
    with pytest.raises(InputFileError, match="line 6"):
        read_pts(words)
    open_ = tmp_path / "nobrace.pts"
    open_.write_text("\n".join(good[:-1]) + "\n")
    with pytest.raises(InputFileError, match="'}'"):
        read_pts(open_)
    nostart = tmp_path / "nostart.pts"
    nostart.write_text("\n".join(good[:2] + good[3:]) + "\n")
    with pytest.raises(InputFileError, match="'{'"):
        read_pts(nostart)
    with pytest.raises(ValueError):
        write_pts(tmp_path / "nan.pts", np.full((68, 2), np.nan))
    same = write_pts(tmp_path / "same.pts", np.full((68, 2), 40.0))
    with pytest.raises(InputFileError, match="same.pts.*degenerate"):
        read_pts(same)
    line = write_pts(tmp_path / "line.pts", np.stack([i, 2 * i + 1], axis=1))
    with pytest.raises(InputFileError, match="line.pts.*one line"):
        read_pts(line)


# ---------------------------------------------------------------- EXIF orientation
@pytest.mark.parametrize("orientation", [1, 3, 6, 8, 2, 5])
def test_exif_orientation_is_applied(tmp_path, orientation):
    """Pixels stored as a phone stores them + the tag = the upright picture, as a viewer shows it."""
    from PIL import ImageOps

    from mitsuface.io.image import exif_orientation

    rng = np.random.default_rng(orientation)
    upright = rng.integers(0, 256, (40, 56, 3), dtype=np.uint8)  # not square: a rotation changes the shape
    # the stored pixels: the upright image transformed by the inverse of what the tag asks a viewer to do
    inverse = {1: None, 2: Image.Transpose.FLIP_LEFT_RIGHT, 3: Image.Transpose.ROTATE_180,
               5: Image.Transpose.TRANSPOSE, 6: Image.Transpose.ROTATE_90, 8: Image.Transpose.ROTATE_270}[orientation]
    im = Image.fromarray(upright)
    stored = im if inverse is None else im.transpose(inverse)
    exif = Image.Exif()
    exif[0x0112] = orientation
    p = tmp_path / f"o{orientation}.png"
    stored.save(p, exif=exif)
    assert np.array_equal(np.asarray(ImageOps.exif_transpose(Image.open(p))), upright)  # what a viewer shows
    assert exif_orientation(p) == orientation
    Image.fromarray(upright).save(tmp_path / "upright.png")
    np.testing.assert_array_equal(read_image(p), read_image(tmp_path / "upright.png"))


# ---------------------------------------------------------------- result folders
def test_atomic_folder_replaces_as_a_set(tmp_path):
    from mitsuface.io.atomic import RESULT_MARKER, atomic_folder, is_replaceable_result, live_temporaries

    out = tmp_path / "res"
    with atomic_folder(out) as t:
        for name in ("a.txt", "b_1.txt"):
            (t / name).write_text("first")
    assert sorted(q.name for q in out.iterdir()) == [RESULT_MARKER, "a.txt", "b_1.txt"]
    assert is_replaceable_result(out)
    with atomic_folder(out) as t:
        (t / "a.txt").write_text("second")
    assert sorted(q.name for q in out.iterdir()) == [RESULT_MARKER, "a.txt"]  # no stale b_1.txt
    assert (out / "a.txt").read_text() == "second"
    with pytest.raises(RuntimeError):
        with atomic_folder(out) as t:
            (t / "a.txt").write_text("third, half written")
            raise RuntimeError("writer failed")
    assert (out / "a.txt").read_text() == "second"
    assert sorted(q.name for q in tmp_path.iterdir()) == ["res"] and live_temporaries() == []
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "holiday.jpg").write_bytes(b"x")
    assert not is_replaceable_result(tmp_path / "photos")
    (tmp_path / "plain").write_text("x")
    with pytest.raises(NotADirectoryError):
        with atomic_folder(tmp_path / "plain"):
            pass


def test_exr_with_nan_pixels_is_refused(tmp_path):
    img = np.full((40, 40, 3), 0.3, np.float32)
    img[3, 4, 1] = np.inf
    p = write_exr(tmp_path / "inf.exr", img)
    with pytest.raises(InputFileError, match="inf.exr.*NaN or infinity"):
        read_image(p)


def test_srgb_curve_is_colour_sciences_to_the_bit():
    """srgb_encode/srgb_decode compute the curve as colour-science does (without importing it)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    rng = np.random.default_rng(0)
    x = np.concatenate([np.linspace(-0.5, 1.5, 200_001), rng.random(100_000), np.arange(256) / 255.0,
                        [0.0031308, 0.04045, 0.040449936, np.nan, np.inf, -np.inf, 0.0, -0.0]])
    want_enc = np.asarray(colour.cctf_encoding(x, "sRGB"), np.float32)
    want_dec = np.asarray(colour.cctf_decoding(x, "sRGB"), np.float32)
    assert np.array_equal(srgb_encode(x), want_enc, equal_nan=True)
    assert np.array_equal(srgb_decode(x), want_dec, equal_nan=True)
    assert srgb_encode(x.reshape(-1, 1)).shape == (x.size, 1) and srgb_decode(x).dtype == np.float32
