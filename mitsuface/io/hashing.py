"""Checksums of input files (a batch job's key names its inputs by their SHA-256)."""
from __future__ import annotations

import hashlib

__all__ = ["sha256_file"]


def sha256_file(path) -> str:
    """Hex SHA-256 of a file's bytes (read in 1 MB blocks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
