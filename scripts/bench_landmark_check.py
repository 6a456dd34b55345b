"""The landmark check's figures: how far given landmarks lie from the detector's face, on the real
photos with annotated landmarks, each photo's own and the other's (docs/fitting.md#landmarks).

    python scripts/bench_landmark_check.py
"""
from __future__ import annotations

import sys
from pathlib import Path


from mitsuface.data import data_path
from mitsuface.io.image import read_image
from mitsuface.io.landmarks import read_pts
from mitsuface.landmarks.detect import get_detector, landmark_disagreement

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "images"


def main() -> int:
    photos = {"astronaut": (data_path("astronaut.png"), data_path("astronaut.pts")),
              "einstein": (SHARED / "einstein.jpg", SHARED / "einstein.pts")}
    if not photos["einstein"][0].is_file():
        print(f"needs {SHARED} (the shared data)", file=sys.stderr)
        return 2
    det = get_detector("auto")
    images = {k: read_image(img, allow_grey=True) for k, (img, _) in photos.items()}
    for pts_name, (_, pts) in photos.items():
        x = read_pts(pts)
        for img_name, img in images.items():
            d = landmark_disagreement(img, x, det)
            shown = "no face found" if d is None else f"{d:.2f} inter-ocular distances"
            print(f"landmarks of {pts_name:9s} on photo {img_name:9s}: {shown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
