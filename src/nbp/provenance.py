"""Which code made a result: the nbp version and a fingerprint of its source files.

Episodes of a results folder record the fingerprint of the source that ran them, so that a folder
filled partly before and partly after an update (a ``git pull`` between a killed run and its
resume) is noticed, as a changed checkpoint or policy file is (docs/metrics.md)."""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

from nbp import __version__

#: The package's own folder: every ``.py`` file below it is fingerprinted.
PACKAGE_DIR = Path(__file__).resolve().parent


@functools.lru_cache(maxsize=1)
def source_sha256() -> str:
    """SHA-256 over the relative paths and contents of the package's ``.py`` files (docs, data and
    checkpoints excluded: a checkpoint is fingerprinted on its own). Computed once per process."""
    h = hashlib.sha256()
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        if "__pycache__" in path.parts:
            continue
        h.update(path.relative_to(PACKAGE_DIR).as_posix().encode() + b"\0")
        h.update(path.read_bytes() + b"\0")
    return h.hexdigest()


def code_record() -> dict:
    """``{"version", "source_sha256"}`` of the running nbp, for a run's config.json."""
    return {"version": __version__, "source_sha256": source_sha256()}


def source_tag() -> str:
    """The short form of :func:`source_sha256` stored in each episode's file (16 hex digits)."""
    return source_sha256()[:16]
