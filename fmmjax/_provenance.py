"""Which code made a result: the fmmjax version and a digest of its source.

The version number of a development checkout does not change when its code does, so run files,
group caches and checkpoints also record :func:`source_sha256`, and a result written by other
code is never silently reused."""
from __future__ import annotations

import functools
import hashlib
from pathlib import Path

__all__ = ["source_sha256"]


@functools.lru_cache(maxsize=1)
def source_sha256() -> str:
    """SHA-256 (hex) over the package's Python sources: every ``*.py`` under ``fmmjax/``, in
    sorted order of their paths relative to the package, each path and its bytes hashed."""
    root = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(b"\0")
        digest.update(path.read_bytes())
        digest.update(b"\0")
    return digest.hexdigest()
