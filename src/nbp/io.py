"""Writing files so that a killed process never leaves a half-written one."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

from nbp.errors import NbpError

# Files written here get the usual mode (0666 less the umask), not mkstemp's private 0600.
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def output_folder(path: str | Path) -> Path:
    """``path`` as a folder to write into, created with its parents; a one-line :class:`NbpError`
    when that is not possible. Commands call it before any work, not after it."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise NbpError(f"cannot write into {path}: it is a file, not a folder")
    new = [p for p in (path, *path.parents) if not p.exists()]
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise NbpError(f"cannot create folder {path}: {exc.strerror or exc}") from None
    CREATED_FOLDERS.extend(new)  # deepest first
    if not os.access(path, os.W_OK | os.X_OK):
        raise NbpError(f"cannot write into folder {path}: permission denied")
    return path


#: Folders :func:`output_folder` created in this process, deepest first (see :func:`remove_empty_created`).
CREATED_FOLDERS: list[Path] = []


def remove_empty_created() -> None:
    """Remove the folders this process created that are still empty: a command that failed before
    writing anything leaves no empty ``--out`` behind."""
    for folder in list(CREATED_FOLDERS):
        try:
            folder.rmdir()  # only an empty folder
        except OSError:
            pass
    CREATED_FOLDERS.clear()


def output_file(path: str | Path) -> Path:
    """``path`` as a file to write (its folder created, see :func:`output_folder`)."""
    path = Path(path)
    if path.is_dir():
        raise NbpError(f"cannot write {path}: it is a folder")
    output_folder(path.parent if str(path.parent) else ".")
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to a temporary file beside ``path``, then rename it over ``path``. A write that
    fails (a full disk, a folder made read-only) leaves no temporary behind and is a one-line
    :class:`NbpError` naming ``path`` (the OS's own error names no file for a full disk)."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.chmod(tmp, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise NbpError(f"cannot write {path}: {exc.strerror or exc}") from None
        raise


def atomic_write_torch(path: str | Path, obj) -> None:
    """``torch.save(obj, path)``, atomically (:func:`atomic_write_bytes`): serialised in memory
    first, because torch's own file writer meets a full disk with a ``RuntimeError`` and leaves
    its half-written file."""
    import io

    import torch

    buffer = io.BytesIO()
    torch.save(obj, buffer)
    atomic_write_bytes(path, buffer.getbuffer())


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def write_json(path: str | Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def read_json_object(path: str | Path, advice: str) -> dict:
    """The JSON object in ``path``, or a one-line ``NbpError`` naming the file (missing, damaged,
    or not an object) followed by ``advice`` (what the user can do)."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise NbpError(f"{path} is missing; {advice}") from None
    except (OSError, ValueError) as exc:  # ValueError: bad JSON or bad UTF-8
        raise NbpError(f"{path} is damaged ({exc}); {advice}") from None
    if not isinstance(d, dict):
        raise NbpError(f"{path} is damaged (not a JSON object); {advice}")
    return d


@contextlib.contextmanager
def folder_lock(folder: str | Path, what: str):
    """Hold an exclusive lock on ``folder`` (a ``.lock`` file in it) while the block runs: a second
    process on the same run or results folder is refused in one line instead of interleaving its
    writes. The lock goes with the process (a killed run leaves nothing to clean up)."""
    import fcntl

    path = Path(folder) / ".lock"
    with open(path, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise NbpError(f"another {what} is using {folder} now; wait for it or choose another --out") from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def setting_changes(key: str, old, new) -> list[str]:
    """``"key: old -> new"`` for each leaf setting that differs between two configs (nested
    dictionaries by dotted keys), to name them in an error."""
    if isinstance(old, dict) and isinstance(new, dict):
        return [c for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)
                for c in setting_changes(f"{key}.{k}", old.get(k), new.get(k))]
    def short(value) -> str:
        text = json.dumps(value)
        return text if len(text) <= 60 else text[:57] + "..."

    return [f"{key}: {short(old)} -> {short(new)}"]
