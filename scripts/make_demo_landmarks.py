"""Make the demo photograph's landmarks: mitsuface/data/astronaut.pts.

Copies the public-domain NASA portrait ``astronaut.png`` from the project's shared data
folder into ``mitsuface/data/`` (unchanged, 512x512) if it is not there, runs dlib's
68-point predictor (``mitsuface[detect]``) once and writes the 68 iBUG landmarks as a
1-based ``.pts`` file.  With ``--check PNG`` it also draws the numbered points on the
photo so that a person can look at them (the committed .pts was checked that way).

Usage::

    python scripts/make_demo_landmarks.py [--shared ../shared/data] [--check /tmp/astronaut_check.png]
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mitsuface.data import data_path  # noqa: E402
from mitsuface.io.landmarks import write_pts  # noqa: E402
from mitsuface.landmarks.detect import detect_face, get_detector  # noqa: E402


def draw_check(image: np.ndarray, points: np.ndarray, box, path: Path, zoom: int = 2) -> None:
    """The photo enlarged ``zoom`` times with the points (numbered) and the face box."""
    im = Image.fromarray(image).resize((image.shape[1] * zoom, image.shape[0] * zoom), Image.LANCZOS)
    d = ImageDraw.Draw(im)
    groups = [(range(0, 17), (255, 255, 0)), (range(17, 27), (0, 255, 0)), (range(27, 36), (0, 200, 255)),
              (range(36, 48), (255, 0, 255)), (range(48, 68), (255, 60, 60))]
    l, t, r, b = (v * zoom for v in box)
    d.rectangle([l, t, r, b], outline=(255, 255, 255))
    for idx, colour in groups:
        for i in idx:
            x, y = points[i] * zoom  # internal coords are corner-based: no half-pixel shift
            d.ellipse([x - 2.5, y - 2.5, x + 2.5, y + 2.5], fill=colour)
            d.text((x + 3, y - 10), str(i), fill=colour)
    im.save(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--check", type=Path, default=None, help="also write a PNG with the points drawn")
    args = ap.parse_args(argv)
    photo = data_path("astronaut.png")
    if not photo.exists():
        shutil.copyfile(args.shared / "images" / "astronaut.png", photo)
    image = np.asarray(Image.open(photo).convert("RGB"))
    detection, notes = detect_face(image, get_detector("dlib"), source=photo)
    for n in notes:
        print("note:", n)
    out = write_pts(data_path("astronaut.pts"), detection.points)
    print(f"wrote {out}: face box {tuple(round(v) for v in detection.box)}, score {detection.score:.2f}")
    if args.check:
        draw_check(image, detection.points, detection.box, args.check)
        print(f"wrote {args.check}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
