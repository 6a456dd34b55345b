"""``mitsuface edit FITDIR``: a fit's reconstruction edited (heavier, thinner, smiling ...) and
rendered back into the photo under the fitted light; the texture follows by correspondence."""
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
from .relight import RECONSTRUCTION_SPP, face_frame, in_photo
from .report import BACKGROUND, label_tile

__all__ = ["edit_fit", "EDIT_SHEET", "SHEET_TILE_PX"]

EDIT_SHEET = (("original", {}, {}), ("heavier", {"fullness": 1.5}, {}), ("thinner", {"fullness": -1.5}, {}),
              ("frowning", {"frown": 1.0}, {}), ("smiling", {"smile": 1.0}, {}))
"""The paper's sequence of edits (Fig. 8): name, attributes, expressions; the sheet of an
``edit --sheet`` that asks for no edit."""
SHEET_TILE_PX = 320
"""Width of a sheet's tiles."""


def _describe(attributes, expressions) -> str:
    parts = [f"{k}={v:+g}" for k, v in (attributes or {}).items()] + [f"{k}={v:g}" for k, v in (expressions or {}).items()]
    return ", ".join(parts) or "no edit"


def edit_fit(model: MorphableModel, fd: FitFolder, out, *, attributes=None, expressions=None, sheet: bool = False,
             spp: int = RECONSTRUCTION_SPP, seed: int = 0, name: str = "edited") -> dict[str, Path]:
    """Edit a fit's reconstruction and render it into the photo under the fitted light.

    Files, added to ``out`` as the JSON form of ``edit`` does: ``NAME.png`` (the photo at its
    own size with the edited face), ``NAME_face.png`` (the same around the face, at the
    render's resolution), ``NAME_render.png``, ``NAME.json`` (parameters), ``NAME_mesh.obj``
    (+ ``.mtl``, texture ``.png``); with ``sheet``, ``NAME_sheet.png``: the original and the
    edit side by side, labelled (without an edit, the paper's sequence: original, heavier,
    thinner, frowning, smiling).
    """
    from ..render.relight import render_textured

    p = fd.params[0]
    frame = face_frame(p, fd.photos[0], fd.landmarks[0])

    def render(c, seed_):
        """(photo composite at full size or None, the face composite at render size, rgb, alpha)."""
        rgb, alpha = render_textured(model, p.replace(coefficients=c), fd.texture, camera=frame.camera, spp=spp,
                                     seed=seed_, extra_colors=fd.extra_colors)
        if frame.photo is None:
            return None, rgb * alpha[..., None] + BACKGROUND * (1 - alpha[..., None]), rgb, alpha
        mask = soft_face_mask(alpha, frame.landmarks)
        face = composite(frame.crop, as_photo(rgb, p), mask)
        return in_photo(frame, lambda ph, up: composite(ph, up(as_photo(rgb, p)), up(mask))), face, rgb, alpha

    c = edit_coefficients(model, p.coefficients, attributes, expressions)
    tmp = Path(out)  # like the JSON form of edit, files are added to the folder (each written atomically)
    tmp.mkdir(parents=True, exist_ok=True)
    full, face, rgb, alpha = render(c, seed)
    names = [f"{name}.png", f"{name}_face.png", f"{name}_render.png", f"{name}.json", f"{name}_mesh.obj",
             f"{name}_mesh.mtl", f"{name}_mesh.png"]
    write_png(tmp / f"{name}.png", face if full is None else full)
    write_png(tmp / f"{name}_face.png", face)
    write_png(tmp / f"{name}_render.png", rgb * alpha[..., None])
    p.replace(coefficients=c, model_id=model.id).save(tmp / f"{name}.json")
    save_mesh(tmp / f"{name}_mesh.obj", model.vertices(c), model.triangles, texcoords=model.texcoords,
              face_texcoords=model.face_texcoords, texture=fd.texture)
    if sheet:
        if attributes or expressions:
            cells = [("original", render(p.coefficients, seed + 1)[1]), (_describe(attributes, expressions), face)]
        else:
            cells = [(label, render(edit_coefficients(model, p.coefficients, at, ex), seed + 1 + i)[1])
                     for i, (label, at, ex) in enumerate(EDIT_SHEET)]
        write_png(tmp / f"{name}_sheet.png", np.concatenate([label_tile(_resized(img), label) for label, img in cells],
                                                            axis=1))
        names.append(f"{name}_sheet.png")
    return {n: tmp / n for n in sorted(names)}


def _resized(img, size: int = SHEET_TILE_PX):
    h, w = img.shape[:2]
    return resize_image(img, size, max(1, int(round(size * h / w))))
