"""Regenerate the reference images of tests/test_render_reference.py.

Usage::

    python scripts/make_reference_images.py                 # every case
    python scripts/make_reference_images.py tiny_phong ...  # some cases
    python scripts/make_reference_images.py --list

Writes ``tests/data/reference/<case>.exr`` (64 x 64 linear RGB + ``alpha``), a PNG
preview under ``tests/data/reference/preview/`` and the model id of each case in
``tests/data/reference/models.json``, and prints the seed-to-seed noise that the
test thresholds are based on.  The cases and their parameters live in the test file,
so that the test and this script cannot drift apart (running the test file as a script
does the same).  Regenerate only after an intended change of the renderer, and look at
the previews before committing them.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parents[1] / "tests"


def main(argv=None) -> int:
    sys.path.insert(0, str(TESTS))
    import test_render_reference as ref

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", help=f"cases to regenerate (default: all of {', '.join(ref.CASES)})")
    ap.add_argument("--list", action="store_true", help="list the cases and exit")
    ap.add_argument("--no-noise", action="store_true", help="skip the noise measurement (faster)")
    a = ap.parse_args(argv)
    if a.list:
        for c in ref.CASES.values():
            print(f"{c.name}: {c.model} model, {c.renderer}/{c.integrator}, {c.spp} spp")
        return 0
    unknown = [c for c in a.cases if c not in ref.CASES]
    if unknown:
        ap.error(f"unknown cases {unknown}; known: {list(ref.CASES)}")
    ref.regenerate(a.cases or None, noise=not a.no_noise)
    return 0


if __name__ == "__main__":
    sys.exit(main())
