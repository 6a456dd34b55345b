"""Write the procedural HDR environment map of ``scenes/envmap.xml``.

A lat-long (equirectangular) linear-RGB EXR in Mitsuba's ``envmap`` convention: pixel
column u in [0, 1) is the azimuth ``phi = 2 pi u`` and row v (0 at the top) the polar
angle ``theta = pi v`` from +y (up), direction ``(sin theta sin phi, cos theta,
-sin theta cos phi)`` in the map's frame.  Contents: a sky (deep blue at the zenith,
pale at the horizon), a small bright sun, a warm glow around it, a soft overcast band,
and a brownish-grey ground with a brighter horizon band; radiance in linear units
(the sky ~0.3-1.2, the sun 1500 over a 2.5-degree disk, so that on a surface facing
it the sun gives about 4x the sky's irradiance, as on a clear day).

Usage::

    .venv/bin/python scripts/make_envmap.py                       # scenes/sky_envmap.exr, 256 x 128
    .venv/bin/python scripts/make_envmap.py --width 512 --sun-elevation 25 --out my.exr
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def directions(width: int, height: int) -> np.ndarray:
    """(H, W, 3) unit directions of the pixel centres (Mitsuba's envmap mapping)."""
    u = (np.arange(width) + 0.5) / width
    v = (np.arange(height) + 0.5) / height
    phi, theta = np.meshgrid(2.0 * np.pi * u, np.pi * v)
    st = np.sin(theta)
    return np.stack([st * np.sin(phi), np.cos(theta), -st * np.cos(phi)], axis=-1)


def sky(width: int = 256, height: int = 128, *, sun_azimuth_deg: float = 40.0, sun_elevation_deg: float = 35.0,
        sun_radius_deg: float = 2.5, sun_radiance: float = 1500.0) -> np.ndarray:
    """(H, W, 3) float32 linear RGB radiance.

    The sun's azimuth is measured in the map's frame from its -z axis towards +x.
    ``scenes/envmap.xml`` turns the map by 180 degrees about y, so that there the sun
    (azimuth 40, elevation 35) lights the face from the front, above and the image's left.
    """
    d = directions(width, height)
    y = d[..., 1]
    az, el = math.radians(sun_azimuth_deg), math.radians(sun_elevation_deg)
    s = np.array([math.cos(el) * math.sin(az), math.sin(el), -math.cos(el) * math.cos(az)])
    cos_sun = np.clip(d @ s, -1.0, 1.0)
    ang = np.degrees(np.arccos(cos_sun))

    up = np.clip(y, 0.0, 1.0)
    zenith = np.array([0.10, 0.22, 0.55])
    horizon = np.array([0.85, 0.90, 1.00])
    t = up[..., None] ** 0.45
    img = (1.0 - t) * horizon + t * zenith
    img = img + 0.25 * np.exp(-(ang / 25.0) ** 2)[..., None] * np.array([1.0, 0.85, 0.6])  # glow
    img = img + 0.15 * np.exp(-((y - 0.25) / 0.08) ** 2)[..., None]  # a soft overcast band
    ground = np.array([0.20, 0.17, 0.13]) * (0.6 + 0.4 * np.exp(-(-y / 0.15)))[..., None]
    img = np.where((y < 0)[..., None], ground, img)
    # the sun: a disk with a smooth edge (a few pixels wide at 256 x 128)
    disk = np.clip((sun_radius_deg - ang) / 1.0 + 0.5, 0.0, 1.0)
    img = img + sun_radiance * disk[..., None] * np.array([1.0, 0.93, 0.82])
    return img.astype(np.float32)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "scenes" / "sky_envmap.exr"))
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=None, help="default: width / 2")
    ap.add_argument("--sun-azimuth", type=float, default=40.0, help="degrees")
    ap.add_argument("--sun-elevation", type=float, default=35.0, help="degrees")
    ap.add_argument("--sun-radiance", type=float, default=1500.0)
    a = ap.parse_args(argv)
    from mitsuface.io.image import write_exr

    img = sky(a.width, a.height or a.width // 2, sun_azimuth_deg=a.sun_azimuth, sun_elevation_deg=a.sun_elevation,
              sun_radiance=a.sun_radiance)
    path = write_exr(a.out, img)
    print(f"wrote {path} ({img.shape[1]} x {img.shape[0]}, {path.stat().st_size / 1024:.0f} KB, "
          f"max {img.max():.0f}, mean {img.mean():.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
