"""``mitsuface edit FITDIR``: a fit's reconstruction edited (heavier, thinner, smiling ...) and
rendered back into the photo; the texture follows by correspondence."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..imaging import composite, resize_image
from ..io.image import write_png
from ..io.mesh import save_mesh
from ..model.morphable import MorphableModel
from ..model.synthesis import edit_coefficients
from .compose import as_photo, soft_face_mask
from .folder import FitFolder
from .relight import RECONSTRUCTION_SPP, _face_view

__all__ = ["edit_fit", "EDIT_SHEET"]


EDIT_SHEET = (("original", {}, {}), ("heavier", {"fullness": 1.5}, {}), ("thinner", {"fullness": -1.5}, {}),
              ("frowning", {"frown": 1.0}, {}), ("smiling", {"smile": 1.0}, {}))
"""The paper's sequence of edits (Fig. 8): name, attributes, expressions."""


def edit_fit(model: MorphableModel, fd: FitFolder, out, *, attributes=None, expressions=None, sheet: bool = False,
             spp: int = RECONSTRUCTION_SPP, seed: int = 0, name: str = "edited") -> dict[str, Path]:
    """Edit a fit's reconstruction (the texture follows by correspondence) and render it
    into the photo under the fitted light: ``NAME.png`` (composite), ``NAME_render.png``,
    ``NAME.json`` (parameters), ``NAME_mesh.obj`` (+ ``.mtl``, texture ``.png``); files are
    added to ``out`` as the JSON form of ``edit`` does; ``--sheet``: ``sheet.png`` with
    the paper's sequence (original, heavier, thinner, frowning, smiling) as composites."""
    from ..render.relight import render_textured

    p = fd.params[0]
    cam, photo, lm = _face_view(p, fd.photos[0], fd.landmarks[0])

    def into_photo(c, seed_):
        q = p.replace(coefficients=c)
        rgb, alpha = render_textured(model, q, fd.texture, camera=cam, spp=spp, seed=seed_,
                                     extra_colors=fd.extra_colors)
        if photo is None:
            return rgb * alpha[..., None] + 0.18 * (1 - alpha[..., None]), rgb, alpha
        return composite(photo, as_photo(rgb, p), soft_face_mask(alpha, lm)), rgb, alpha

    c = edit_coefficients(model, p.coefficients, attributes, expressions)
    tmp = Path(out)  # like the JSON form of edit, files are added to the folder (each written atomically)
    tmp.mkdir(parents=True, exist_ok=True)
    names = []
    comp, rgb, alpha = into_photo(c, seed)
    write_png(tmp / f"{name}.png", comp)
    write_png(tmp / f"{name}_render.png", rgb * alpha[..., None])
    p.replace(coefficients=c, model_id=model.id).save(tmp / f"{name}.json")
    save_mesh(tmp / f"{name}_mesh.obj", model.vertices(c), model.triangles, texcoords=model.texcoords,
              face_texcoords=model.face_texcoords, texture=fd.texture)
    if sheet:
        tiles = []
        for i, (label, at, ex) in enumerate(EDIT_SHEET):
            cc = edit_coefficients(model, p.coefficients, at, ex)
            tiles.append(_resized(into_photo(cc, seed + 1 + i)[0]))
        write_png(tmp / "sheet.png", np.concatenate(tiles, axis=1))
        names.append("sheet.png")
    names += [f"{name}.png", f"{name}_render.png", f"{name}.json", f"{name}_mesh.obj", f"{name}_mesh.mtl",
              f"{name}_mesh.png"]
    return {n: tmp / n for n in sorted(names)}


def _resized(img, size: int = 320):
    h, w = img.shape[:2]
    return resize_image(img, size, max(1, int(round(size * h / w))))
