"""Texture albedo in the renderer and illumination-corrected texture extraction.

Real parts throughout: the default model's UV layout, real Mitsuba renders (64^2-128^2),
real files read back with trimesh and Mitsuba.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mitsuface.model.morphable import FaceCoefficients
from mitsuface.params import Camera, Illumination, Pose, RenderParameters

TEX_RES = 256


@pytest.fixture(scope="module")
def model():
    from mitsuface.data import load_default_model

    return load_default_model()


def _params(model, yaw=0.3, size=128, focal=350.0):
    rng = np.random.default_rng(0)
    c = FaceCoefficients(rng.normal(size=model.shape.n_components).astype(np.float32) * 0.5,
                         rng.normal(size=model.color.n_components).astype(np.float32),
                         np.zeros(model.n_expressions, np.float32))
    return RenderParameters(c, Pose(yaw, 0.05, 0.0, (0.0, 0.0, -900.0)), Camera(size, size, focal),
                            Illumination((0.35, 0.35, 0.35), (2.2, 2.2, 2.2), 0.5, 0.3), model_id=model.id)


def _detail(model, p, R=TEX_RES):
    """The model's albedo times a smooth +-25 % checker: detail the colour model lacks."""
    from mitsuface.texture.extract import model_albedo_texture

    base = model_albedo_texture(model, p.coefficients, R)
    yy, xx = np.mgrid[0:R, 0:R] / R
    return base, np.clip(base * (1 + 0.25 * np.sin(xx * 60) * np.sin(yy * 45))[..., None], 0, 1).astype(np.float32)


def test_uv_layout_has_no_overlaps_and_few_seams(model):
    from mitsuface.model.uv import layout_report

    rep = layout_report(model, resolution=256)
    assert rep["texels_covered_twice"] == 0
    assert rep["flipped_triangles"] == 0 and rep["degenerate_triangles"] == 0
    assert rep["seam_vertices"] < 0.05 * rep["model_vertices"] and rep["max_uvs_per_vertex"] == 2
    assert 0.5 < rep["used_fraction"] <= 1.0


@pytest.mark.parametrize("renderer", ["pbr", "phong"])
def test_texture_albedo_renders_like_vertex_albedo(variant, model, renderer):
    """The model's albedo baked into the UV layout renders as the per-vertex albedo does
    (same seed; Phong is deterministic up to pixel jitter, PBR within its noise)."""
    from mitsuface.render.albedo_source import TextureAlbedo
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings
    from mitsuface.texture.extract import model_albedo_texture

    p = _params(model, size=64, focal=175.0)
    tex = model_albedo_texture(model, p.coefficients, 512)
    s = RenderSettings(renderer=renderer, spp=32)
    a, aa = FaceRenderer(model, p.camera, s).render_numpy(p, seed=3)
    b, ba = FaceRenderer(model, p.camera, s, albedo=TextureAlbedo(tex)).render_numpy(p, seed=3)
    c, _ = FaceRenderer(model, p.camera, s).render_numpy(p, seed=4)
    m = aa > 0.999
    np.testing.assert_array_equal(aa, ba)
    noise = np.abs(a - c)[m].mean()
    assert np.abs(a - b)[m].mean() < max(2 * noise, 2e-3)
    # a mean-level check that averages noise away: the texture source is not darker/brighter
    assert abs(b[m].mean() / a[m].mean() - 1) < 0.01


@pytest.mark.parametrize("renderer", ["pbr", "phong"])
def test_texture_albedo_is_differentiable(variant, model, renderer):
    """d mean(image) / d texture: AD against a central finite difference of a uniform
    texel offset (same seed both sides)."""
    import drjit as dr

    from mitsuface.render.albedo_source import TextureAlbedo
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    p = _params(model, size=64, focal=175.0)
    tex = np.full((64, 64, 3), 0.4, np.float32)
    r = FaceRenderer(model, p.camera, RenderSettings(renderer=renderer, spp=8), albedo=TextureAlbedo(tex))
    r.set_material(p)
    v = r.variables(p)
    dr.enable_grad(v["texture"])
    img = r.render(v, seed=5)
    loss = dr.mean(img.rgb[0] + img.rgb[1] + img.rgb[2])
    dr.backward(loss)
    ad = float(dr.sum(dr.grad(v["texture"])).numpy().item())
    h = 0.05
    vals = []
    for sgn in (1, -1):
        with dr.suspend_grad():
            w = r.variables(p)
            w["texture"] = w["texture"] + sgn * h
            out = r.render(w, seed=5)
            vals.append(float(dr.mean(out.rgb[0] + out.rgb[1] + out.rgb[2]).numpy().item()))
    fd = (vals[0] - vals[1]) / (2 * h)
    assert fd > 0
    assert abs(ad - fd) / fd < 0.03


@pytest.fixture(scope="module")
def extraction_case(variant, model):
    """A render with a known detailed albedo, extracted twice (two render seeds)."""
    from mitsuface.render.albedo_source import TextureAlbedo
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings
    from mitsuface.texture.extract import ExtractionSettings, extract_texture

    p = _params(model, yaw=0.7)
    base, truth = _detail(model, p)
    r = FaceRenderer(model, p.camera, RenderSettings(spp=128), albedo=TextureAlbedo(truth))
    img1, _ = r.render_numpy(p, seed=1)
    img2, _ = r.render_numpy(p, seed=2)
    s = ExtractionSettings(resolution=TEX_RES, ambient_spp=32)
    e1 = extract_texture(model, img1, p, settings=s, seed=7)
    e2 = extract_texture(model, img2, p, settings=s, seed=8)
    return p, base, truth, e1, e2


def test_extraction_recovers_known_albedo(extraction_case):
    """Where the confidence is high the extracted albedo is the truth within a tolerance
    set from the noise: twice the seed-to-seed difference of two extractions plus the
    resampling blur of a 128^2 render (measured here: the albedo error of the extracted
    is ~1/8 of the model's)."""
    p, base, truth, e1, e2 = extraction_case
    hi = (e1.confidence > 0.8) & (e2.confidence > 0.8)
    assert hi.sum() > 0.1 * e1.covered.sum()
    noise = np.abs(e1.extracted - e2.extracted)[hi].mean()
    err = np.abs(e1.extracted - truth)[hi].mean()
    model_err = np.abs(base - truth)[hi].mean()
    assert err < 2.0 * noise + 0.1 * model_err, (err, noise, model_err)
    assert err < 0.25 * model_err
    # and the final (blended) texture is at least as good there
    assert np.abs(e1.albedo - truth)[hi].mean() < 0.3 * model_err


def test_confidence_is_zero_where_the_camera_cannot_see(variant, model, extraction_case):
    """Texels facing away from the camera, or hidden behind nearer surface (their depth
    5 mm behind every depth of a numpy z-buffer around their pixel -- an independent check
    of the Mitsuba ray queries) have confidence 0."""
    from mitsuface.model.geometry import vertex_normals
    from mitsuface.texture.maps import texel_map

    p, base, truth, e1, e2 = extraction_case
    tm = texel_map(model, TEX_RES)
    V = p.pose.transform(model.vertices(p.coefficients))
    ids = tm.ids
    P = tm.interpolate(V, ids)
    N = tm.interpolate(vertex_normals(V, model.triangles, weighting="angle"), ids)
    away = np.einsum("ij,ij->i", N, -P) < 0
    conf = e1.confidence.reshape(-1)[ids]
    assert away.sum() > 1000
    assert np.all(conf[away] == 0)
    # an independent occlusion test: mitsuface's numpy z-buffer (model/preview.py)
    from mitsuface.model.preview import rasterize
    from mitsuface.params import project_points

    W = p.camera.width_px
    tri, bary = rasterize(project_points(V, p.camera), V[:, 2], model.triangles, W, W)
    zbuf = np.where(tri >= 0, -(V[model.triangles[np.maximum(tri, 0)], 2] * bary).sum(-1), np.inf)
    zmax = zbuf.copy()  # farthest visible depth in the 3x3 neighbourhood
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            zmax = np.maximum(zmax, np.roll(np.roll(zbuf, dy, 0), dx, 1))
    xy = project_points(P, p.camera)
    j = np.clip(xy[:, 0].astype(int), 0, W - 1)
    i = np.clip(xy[:, 1].astype(int), 0, W - 1)
    hidden = np.isfinite(zmax[i, j]) & (-P[:, 2] > zmax[i, j] + 5.0) & ~away  # 5 mm behind what is seen
    assert hidden.sum() > 100
    assert np.all(conf[hidden] == 0)


def test_occluded_texels_fall_back_to_the_model(extraction_case):
    """Texels the camera cannot see (confidence 0) get the model's albedo (times the tone
    field, ~1 here because the photo's albedo agrees with the model's on average), not
    the photo's detail and not a hole."""
    p, base, truth, e1, e2 = extraction_case
    unseen = (e1.confidence == 0) & e1.covered
    assert unseen.sum() > 0.2 * e1.covered.sum()
    assert np.abs(e1.albedo - base)[unseen].mean() < 0.01
    assert np.abs(e1.albedo - truth)[unseen].mean() > 2 * np.abs(e1.albedo - base)[unseen].mean()
    assert np.all(e1.albedo[e1.covered].max(-1) > 0)  # no black holes


def test_multi_photo_blend_covers_both_sides(variant, model):
    from mitsuface.render.albedo_source import TextureAlbedo
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings
    from mitsuface.texture.extract import ExtractionSettings, blend_extractions, extract_texture

    s = ExtractionSettings(resolution=128, ambient_spp=8)
    items = []
    for yaw in (0.7, -0.7):
        p = _params(model, yaw=yaw, size=64, focal=175.0)
        base, truth = _detail(model, p, 128)
        img, _ = FaceRenderer(model, p.camera, RenderSettings(spp=16), albedo=TextureAlbedo(truth)).render_numpy(p)
        items.append(extract_texture(model, img, p, settings=s))
    both = blend_extractions(items, model, s)
    c0, c1, cb = ((e.confidence > 0.5).sum() for e in (*items, both))
    assert cb > 1.3 * max(c0, c1)
    assert np.all(both.confidence >= np.maximum(items[0].confidence, items[1].confidence) - 1e-6)


@pytest.fixture(scope="module")
def written(tmp_path_factory, variant, model, extraction_case):
    from mitsuface.results.write import write_texture_files

    p, base, truth, e1, e2 = extraction_case
    d = tmp_path_factory.mktemp("tex")
    return d, write_texture_files(model, e1, p, d), p, e1


def test_obj_and_glb_open_with_their_texture(written):
    import trimesh

    d, files, p, e1 = written
    for name in ("face.obj", "face.glb"):
        mesh = trimesh.load(d / name, force="mesh")
        assert isinstance(mesh.visual, trimesh.visual.TextureVisuals)
        mat = mesh.visual.material
        img = getattr(mat, "image", None) or getattr(mat, "baseColorTexture", None)
        assert img is not None and img.size == (TEX_RES, TEX_RES)
        uv = mesh.visual.uv
        assert uv is not None and uv.shape[0] == mesh.vertices.shape[0] and uv.min() >= 0 and uv.max() <= 1
        # the texture is the albedo (sRGB 8 bit)
        from mitsuface.io.image import srgb_decode

        lin = srgb_decode(np.asarray(img.convert("RGB"), np.float32) / 255.0)
        assert np.abs(lin - e1.albedo).mean() < 0.01


def test_scene_xml_renders_to_the_fit(written, model):
    """``mitsuba.load_file`` renders scene.xml like the face renderer with the same texture
    (path tracer both): the 8x8-block means agree within their noise, no bias > 1 %."""
    import mitsuba as mi

    from mitsuface.render.albedo_source import TextureAlbedo
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    d, files, p, e1 = written
    scene = mi.load_file(str(d / "scene.xml"), spp=64)
    a = np.asarray(mi.render(scene, seed=2).numpy(), np.float32)
    r = FaceRenderer(model, p.camera, RenderSettings(integrator="path", spp=64, pixel_filter="gaussian"),
                     albedo=TextureAlbedo(e1.albedo))
    b, ba = r.render_numpy(p, seed=3)
    b2, _ = r.render_numpy(p, seed=4)
    m = (a[..., 3] > 0.99) & (ba > 0.99)
    assert abs(a[..., 3] - ba).mean() < 0.01
    ratio = a[..., :3][m].sum() / b[m].sum()
    assert abs(ratio - 1) < 0.01

    def blocks(x):
        return x.reshape(16, 8, 16, 8, 3).mean(axis=(1, 3))

    mb = blocks(np.repeat(m[..., None], 3, -1).astype(np.float32)) > 0.999
    noise_b = np.abs(blocks(b2) - blocks(b))[mb].mean()
    assert np.abs(blocks(a[..., :3]) - blocks(b))[mb].mean() < 4 * noise_b + 2e-3


def test_corrupt_texture_is_a_clear_error(tmp_path, model):
    from mitsuface.io.errors import InputFileError
    from mitsuface.results.folder import read_texture

    bad = tmp_path / "albedo.exr"
    bad.write_bytes(b"not an exr")
    with pytest.raises(InputFileError) as e:
        read_texture(bad, model)
    assert "albedo.exr" in str(e.value)
    with pytest.raises(InputFileError):
        read_texture(tmp_path / "missing.exr", model)


def test_mouth_cavity_follows_the_fitted_lips(model):
    """The cavity sits behind the inner lip line of the face it is added to and opens with
    the jaw; it is dark."""
    from mitsuface.render.scene_file import MOUTH_INTERIOR, add_mouth_cavity

    def cavity(jaw):
        e = np.zeros(model.n_expressions, np.float32)
        e[list(model.expressions.names).index("jawOpen")] = jaw
        c = FaceCoefficients(np.zeros(model.shape.n_components, np.float32),
                             np.zeros(model.color.n_components, np.float32), e)
        V = model.vertices(c)
        Vx, Tx, Cx = add_mouth_cavity(model, V, model.triangles, model.colors(c))
        return V[model.ibug68][60:68], Vx[model.n_vertices:], Cx[model.n_vertices:]

    lips0, cav0, col0 = cavity(0.0)
    lips1, cav1, col1 = cavity(0.8)
    for lips, cav in ((lips0, cav0), (lips1, cav1)):
        assert np.all(cav[:, 2] < lips[:, 2].max())  # behind the lips
        assert np.linalg.norm(cav[:, :2].mean(0) - lips[:, :2].mean(0)) < 6.0  # centred on the mouth (mm)
    assert np.ptp(cav1[:, 1]) > np.ptp(cav0[:, 1]) + 3.0  # opens with the jaw
    assert np.allclose(col0, MOUTH_INTERIOR) and max(MOUTH_INTERIOR) < 0.05


def _open_mouth(model, jaw):
    e = np.zeros(model.n_expressions, np.float32)
    e[list(model.expressions.names).index("jawOpen")] = jaw
    return FaceCoefficients(np.zeros(model.shape.n_components, np.float32),
                            np.zeros(model.color.n_components, np.float32), e)


def test_teeth_sit_behind_the_lips_and_show_when_the_mouth_opens(variant, model):
    """Upper and lower teeth are placed from the fitted lips: behind them, inside the mouth's
    width, closed mouth hiding them; a path-traced open mouth shows bright teeth where the
    cavity alone shows a dark hole."""
    from mitsuface.model.geometry import inside_polygon
    from mitsuface.params import project_points
    from mitsuface.render.relight import render_textured
    from mitsuface.render.scene_file import TOOTH_ENAMEL, teeth_mesh
    from mitsuface.texture.extract import model_albedo_texture

    for jaw in (0.0, 0.6):
        V = np.asarray(model.vertices(_open_mouth(model, jaw)), np.float64)
        lips = V[model.ibug68][60:68]
        tv, tt, tc = teeth_mesh(lips)
        assert tt.max() < tv.shape[0] and np.all(np.isfinite(tv))
        assert np.all(tv[:, 2] < min(lips[2, 2], lips[6, 2]) - 2.0)  # behind the middle of the lips
        ends = np.abs(tv[:, 0] - lips[:, 0].mean()) > 0.99 * np.abs(tv[:, 0] - lips[:, 0].mean()).max()
        assert np.all(tv[ends, 2] < max(lips[0, 2], lips[4, 2]))  # the arch curves back past the corners
        assert np.ptp(tv[:, 0]) < np.ptp(lips[:, 0]) + 2.0  # no wider than the mouth
        assert np.isclose(tc, TOOTH_ENAMEL).all(axis=1).mean() > 0.5  # mostly enamel
    # a path-traced frontal view of the open mouth: the opening shows teeth
    c = _open_mouth(model, 0.6)
    p = RenderParameters(c, Pose(0.0, 0.0, 0.0, (0.0, 0.0, -600.0)), Camera(160, 160, 600.0),
                         Illumination((0.4, 0.4, 0.4), (2.0, 2.0, 2.0), 0.0, 0.2), model_id=model.id)
    img, _ = render_textured(model, p, model_albedo_texture(model, c, 128), spp=16)
    V = np.asarray(model.vertices(c), np.float64)
    cam_pts = V @ p.pose.rotation.T + np.asarray(p.pose.translation_mm)
    xy = project_points(cam_pts[model.ibug68][60:68], p.camera)
    yy, xx = np.mgrid[0:160, 0:160] + 0.5
    inside = inside_polygon(np.stack([xx.ravel(), yy.ravel()], 1), xy).reshape(160, 160)
    assert inside.sum() > 30, inside.sum()
    lum = img.mean(axis=2)[inside]
    assert np.mean(lum > 0.15) > 0.4, np.percentile(lum, [10, 50, 90])  # teeth, not a dark hole
    assert np.mean(lum < 0.1) > 0.05  # with the dark gap between the rows and the cavity


def test_dark_regions_leave_the_texture_but_moles_and_the_eyes_stay(model):
    """Hair over the forehead is dark beyond skin detail over a region: those texels' confidence
    goes to 0 (the model's albedo fills them); moles and freckles, as dark but small, keep
    theirs, and so do the brows, lashes, nostrils and lips, dark by nature."""
    from mitsuface.texture.extract import ExtractionSettings, _outlier_weight, feature_exemption

    R = 256
    s = ExtractionSettings(resolution=R)
    M = np.full((R, R, 3), 0.5)
    rho = M.copy()
    rho[40:100, 60:160] *= 0.12  # a fringe of hair
    for y, x in ((150, 50), (170, 120), (200, 200), (140, 220)):
        rho[y - 1:y + 2, x - 1:x + 2] *= 0.2  # moles
    conf = np.ones((R, R))
    w = _outlier_weight(rho, conf, M, s)
    assert np.all(w[45:95, 65:155] == 0.0)
    for y, x in ((150, 50), (170, 120), (200, 200), (140, 220)):
        assert w[y, x] == 1.0
    assert np.all(w[120:, :] == 1.0)
    # off switch
    assert np.all(_outlier_weight(rho, conf, M, ExtractionSettings(resolution=R, outlier_ratio=0.0)) == 1.0)
    # the features are exempt; the forehead and the cheeks are not
    mean = model.shape.mean.reshape(-1, 3)
    L = mean[np.asarray(model.ibug68)]
    brow_up = L[19] + np.array([0.0, 25.0, 0.0])  # 25 mm above the brow: forehead
    assert np.all(feature_exemption(model, np.stack([L[19], L[37], L[33], L[62]])) == 1.0)
    assert np.all(feature_exemption(model, np.stack([brow_up, L[2], L[8]])) == 0.0)
    # it fades between 4 and 7 mm of a feature (no hard-edged discs of kept hair)
    e = feature_exemption(model, L[19] + np.array([[0.0, r, 0.0] for r in (3.0, 5.5, 8.0)]))
    assert e[0] == 1.0 and 0.0 < e[1] < 1.0 and e[2] == 0.0


def test_ratio_transfer_keeps_the_photo_detail_and_stays_sane_in_the_dark():
    """photo x relit / as-fitted: a light twice as bright doubles the photo (its detail
    kept), the renders' noise is filtered before the ratio,
    where the fitted render is black (a mouth) the relit render is used instead of a ratio
    of noise, and a grey photo stays grey."""
    from mitsuface.params import ColorTransform
    from mitsuface.results.compose import ratio_transfer

    rng = np.random.default_rng(0)
    H = W = 64
    o = np.array([0.03, 0.01, 0.0])
    p = RenderParameters(color_transform=ColorTransform(offsets=tuple(o)))
    skin = np.clip(0.3 + 0.1 * rng.normal(size=(H, W, 3)), 0.05, 1)
    photo = (skin + o).astype(np.float32)  # detailed skin, as the camera saw it
    fitted = np.full((H, W, 3), 0.3, np.float32)
    relit = 2.0 * fitted
    mask = np.ones((H, W), np.float32)
    out = ratio_transfer(photo, relit, fitted, mask, p)
    assert np.allclose(out, 2.0 * photo, atol=1e-5)
    # noisy renders: the ratio is smoothed, so the output's noise is far below the ratio's
    nf = fitted * (1 + 0.2 * rng.normal(size=fitted.shape))
    nr = relit * (1 + 0.2 * rng.normal(size=fitted.shape))
    noisy = ratio_transfer(photo, nr, nf, mask, p)
    assert np.std(noisy / photo) < 0.5 * np.std(nr / nf)
    # a black region of the fitted render (the mouth): the relit render (+ offsets), not a ratio
    dark = fitted.copy()
    dark[20:40, 20:40] = 0.0
    r2 = relit.copy()
    r2[20:40, 20:40] = 0.1
    o2 = ratio_transfer(photo, r2, dark, mask, p)
    assert np.allclose(o2[25:35, 25:35], 0.1 + o, atol=1e-5)
    # a grey photo under a coloured relight stays grey
    grey = RenderParameters(color_transform=ColorTransform(contrast=0.0))
    gphoto = np.repeat(skin[..., :1], 3, -1).astype(np.float32)
    tinted = fitted * np.array([2.0, 1.0, 0.5], np.float32)
    og = ratio_transfer(gphoto, tinted, fitted, mask, grey)
    assert np.allclose(og[..., 0], og[..., 2], atol=1e-6)

def test_refinement_by_differentiable_rendering_reduces_the_albedo_error(variant, model):
    """Started from a texture 30 % too dark where the camera sees the face, a few ISRA steps
    against a render of the true texture bring the seen texels back towards the truth (the
    image error falls), and texels no pixel sees do not move."""
    from mitsuface.render.albedo_source import TextureAlbedo
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings
    from mitsuface.render.texture_refine import RefineSettings, refine_texture

    p = _params(model, yaw=0.3, size=96, focal=260.0)
    base, truth = _detail(model, p, 128)
    img, alpha = FaceRenderer(model, p.camera, RenderSettings(spp=64), albedo=TextureAlbedo(truth)).render_numpy(p, seed=3)
    start = (truth * 0.7).astype(np.float32)
    out, losses = refine_texture(model, [img], [p], [np.ones(alpha.shape, np.float32)], start,
                                 settings=RefineSettings(iterations=6, spp=16))
    assert losses[-1] < 0.3 * losses[0], losses
    moved = np.abs(out - start).max(-1) > 1e-6
    assert moved.sum() > 500
    err0 = np.abs(start - truth)[moved].mean()
    err = np.abs(out - truth)[moved].mean()
    assert err < 0.5 * err0, (err, err0)
    # texels hidden behind nearer surface (5 mm behind a numpy z-buffer, as in the
    # confidence test) or outside the picture are not touched
    from mitsuface.model.preview import rasterize
    from mitsuface.params import project_points
    from mitsuface.texture.maps import texel_map

    tm = texel_map(model, 128)
    V = p.pose.transform(model.vertices(p.coefficients))
    W = p.camera.width_px
    tri, bary = rasterize(project_points(V, p.camera), V[:, 2], model.triangles, W, W)
    zbuf = np.where(tri >= 0, -(V[model.triangles[np.maximum(tri, 0)], 2] * bary).sum(-1), np.inf)
    zmax = zbuf.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            zmax = np.maximum(zmax, np.roll(np.roll(zbuf, dy, 0), dx, 1))
    P = tm.interpolate(V, tm.ids)
    xy = project_points(P, p.camera)
    j, i = np.clip(xy[:, 0].astype(int), 0, W - 1), np.clip(xy[:, 1].astype(int), 0, W - 1)
    hidden = np.isfinite(zmax[i, j]) & (-P[:, 2] > zmax[i, j] + 5.0)
    assert hidden.sum() > 1000
    # (measured: 1 of 1980, a bilinear neighbour of a seen texel at the silhouette)
    assert moved.reshape(-1)[tm.ids[hidden]].mean() < 0.01


def test_detail_mode_response_per_scale():
    """``detail_radius`` (off by default) as documented: at R = 256 and R/64 a checker of
    2-texel squares stays, a bump of sigma 4 texels keeps about half its height, one of 16
    texels most of it."""
    from mitsuface.texture.extract import ExtractionSettings, _detail_only

    R = 256
    yy, xx = np.mgrid[0:R, 0:R].astype(np.float64)
    M = np.full((R, R, 3), 0.4)
    fine = 1.0 + 0.2 * (1 - 2 * ((xx // 2 + yy // 2) % 2))  # a checker of 2-texel squares
    s = ExtractionSettings(resolution=R, detail_radius=1.0 / 64)
    assert ExtractionSettings().detail_radius == 0.0
    kept = {}
    for sigma in (4, 16):
        bump = 1.0 + 0.3 * np.exp(-((xx - R / 2) ** 2 + (yy - R / 2) ** 2) / (2 * sigma ** 2))
        out = _detail_only(M * (fine * bump)[..., None], np.ones((R, R)), M, np.ones((R, R), bool), s)[..., 0] / 0.4
        c = slice(R // 2 - 2, R // 2 + 2)
        kept[sigma] = (np.exp(np.log(out[c, c]).mean()) - 1.0) / 0.3
        assert np.ptp(np.log(out[10:20, 10:20])) > 0.95 * np.ptp(np.log(fine[10:20, 10:20]))
    assert 0.4 < kept[4] < 0.65 and kept[16] > 0.8, kept  # measured 0.53, 0.86


def test_patches_cut_off_by_outliers_at_the_edge_leave_the_texture(variant, model):
    """What lies beyond a band of dark outliers and reaches the edge of what the photo shows
    is the occluder's own continuation (fair hair above a fringe's dark strands): it gets no
    confidence, however skin-like its colour.  The face below the band keeps its own, and
    with ``detached_fraction=0`` the patch stays."""
    from mitsuface.render.albedo_source import TextureAlbedo
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings
    from mitsuface.texture.extract import ExtractionSettings, extract_texture, model_albedo_texture

    p = _params(model, yaw=0.0)
    base = model_albedo_texture(model, p.coefficients, TEX_RES)
    r = FaceRenderer(model, p.camera, RenderSettings(spp=32), albedo=TextureAlbedo(base))
    s = ExtractionSettings(resolution=TEX_RES, ambient_spp=8)
    plain = extract_texture(model, r.render_numpy(p, seed=1)[0], p, settings=s)
    col = TEX_RES // 2
    top = int(np.argmax(plain.confidence[:, col] > 0.5))
    band = slice(top + 12, top + 24)
    truth = base.copy()
    truth[band] *= 0.1  # the fringe's dark strands, across the whole width
    r = FaceRenderer(model, p.camera, RenderSettings(spp=32), albedo=TextureAlbedo(truth))
    img = r.render_numpy(p, seed=1)[0]
    on = extract_texture(model, img, p, settings=s)
    off = extract_texture(model, img, p, settings=dataclasses.replace(s, detached_fraction=0.0))
    above = (slice(top + 2, top + 8), slice(col - 10, col + 10))
    below = (slice(top + 60, top + 90), slice(col - 20, col + 20))
    assert off.confidence[above].mean() > 0.3
    assert np.all(on.confidence[above] == 0.0)
    assert on.confidence[top + 15:top + 21, col - 10:col + 10].max() < 0.1  # the band itself: outliers
    assert np.allclose(on.confidence[below], off.confidence[below])
    assert on.confidence[below].mean() > 0.8


def test_tone_field_tends_to_the_median_tone_far_from_the_photo():
    """The fallback's tone: beyond the confident texels it tends to their median tone with
    ``tone_reach`` instead of carrying the tone of their edge (a shadowed hairline, a grazing
    silhouette) over the scalp; inside them both agree."""
    from mitsuface.texture.extract import _tone_field

    R = 256
    M = np.full((R, R, 3), 0.5)
    rho = M.copy()
    conf = np.zeros((R, R))
    conf[96:, :] = 1.0  # the photo sees the lower part
    rho[96:112] *= 0.5  # its edge is dark (the shadow under a fringe)
    covered = np.ones((R, R), bool)
    edge = _tone_field(rho, conf, M, covered, 32, 0.0)
    near = _tone_field(rho, conf, M, covered, 32, 0.06)
    assert edge[:60].mean() < 0.85  # the dark edge's tone carried far up (push-pull alone)
    assert np.allclose(near[:60].mean(), 1.0, atol=0.01)  # the median tone there
    assert np.allclose(near[160:], edge[160:], atol=1e-6)  # inside the photo's texels: the same
    assert np.allclose(near[160:], 1.0, atol=0.02)


def test_extraction_settings_reject_bad_values():
    from mitsuface.texture.extract import ExtractionSettings

    for bad in ({"outlier_fraction": (0.5, 0.25)}, {"outlier_ratio": -0.1}, {"detail_radius": float("nan")},
                {"outlier_radius": 1.5}, {"detached_fraction": 1.5}, {"tone_reach": -0.1}):
        with pytest.raises(ValueError):
            ExtractionSettings(**bad)


@pytest.mark.parametrize("R", [1024, 2048])
def test_a_detached_patch_is_found_at_any_texture_size(R):
    """Issue 29: at 2048 the demo's fair hair above its fringe kept its confidence (the reach of
    "touches what the photo does not show" was 2 texels at every size)."""
    from mitsuface.texture.extract import detached_patches

    k = R / 1024  # the same layout at both sizes
    y, x = np.mgrid[0:R, 0:R] / k
    seen = (np.abs(x - 512) < 400) & (np.abs(y - 512) < 400)  # what the photo shows
    conf = np.zeros((R, R))
    conf[(x - 512) ** 2 + (y - 560) ** 2 < 300 ** 2] = 1.0  # the face
    hair = (np.abs(x - 512) < 60) & (y >= 114) & (y < 200)  # a band 2 texels (at 1024) from the edge, cut off ...
    conf[hair] = 1.0
    conf[(y >= 200) & (y < 262)] = 0.0  # (the fringe)
    cut = detached_patches(conf, seen, 0.25)
    assert cut[hair].all() and not cut[(x - 512) ** 2 + (y - 600) ** 2 < 100 ** 2].any()
