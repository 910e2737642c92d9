"""The one way the package writes a file: atomically, and a folder: built aside, renamed in.

Every writer goes through a temporary file in the target's own folder and ``os.replace``, so a
reader (or a crash, a kill, Ctrl-C) never sees a half-written file. Files are created with mode
0644 (folders 0755) whatever the temporary file's 0600: outputs are shared project files.
``write_folder`` builds a whole folder in a temporary sibling and renames it into place, so a
folder is either the old one or the complete new one. ``check_output_dir`` and
``check_output_file`` validate an output path before any work starts (they create nothing).
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

__all__ = ["FileLocked", "OutputPathError", "atomic_write", "check_output_dir", "check_output_file", "json_safe",
           "move_into_place", "release_lock", "take_lock", "write_bytes", "write_folder", "write_json", "write_table", "write_text",
           "write_yaml"]

FILE_MODE = 0o644
FOLDER_MODE = 0o755


class OutputPathError(ValueError):
    """An output path that cannot be written; ``str()`` is one line naming the path and option."""

    def __init__(self, path: Path | str, option: str, message: str) -> None:
        self.path, self.option, self.message = Path(path), option, message
        super().__init__(f"{path}: {option}: {message}")


def _writable_folder(folder: Path) -> bool:
    # access(2) also answers EROFS (read-only mounts) for root, who passes every mode check
    return os.access(folder, os.W_OK | os.X_OK)


def _creatable(path: Path, option: str) -> None:
    """``path`` does not exist: its nearest existing ancestor must be a writable folder (the
    folders in between are created by the writer)."""
    parent = path.parent
    while not os.path.lexists(parent) and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise OutputPathError(path, option, f"cannot be created: {parent} is a file, not a folder")
    if not _writable_folder(parent):
        raise OutputPathError(path, option, f"cannot be created: {parent} is not writable")


def check_output_dir(path: Path | str, option: str = "--out") -> Path:
    """``path`` as an output folder: an existing writable folder, or creatable (its nearest
    existing ancestor is a writable folder). Raises ``OutputPathError`` otherwise; creates nothing."""
    path = Path(path).absolute()
    if os.path.lexists(path):
        if not path.is_dir():
            raise OutputPathError(path, option, "is a file, not a folder")
        if not _writable_folder(path):
            raise OutputPathError(path, option, "folder is not writable")
    else:
        _creatable(path, option)
    return path


def check_output_file(path: Path | str, option: str = "--out") -> Path:
    """``path`` as an output file written atomically (a temporary file in its folder, then a
    rename): not a folder, and its folder exists and is writable or can be created. Raises
    ``OutputPathError`` otherwise; creates nothing."""
    path = Path(path).absolute()
    if path.is_dir():
        raise OutputPathError(path, option, "is a folder, not a file")
    if os.path.lexists(path.parent):
        if not path.parent.is_dir():
            raise OutputPathError(path, option, f"{path.parent} is a file, not a folder")
        if not _writable_folder(path.parent):
            raise OutputPathError(path, option, f"folder {path.parent} is not writable")
    else:
        _creatable(path, option)
    return path


def atomic_write(path: Path | str, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` on a temporary path beside ``path``, then move it into place.

    The temporary file is removed if ``write`` raises (also on KeyboardInterrupt)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_bytes(path: Path | str, data: bytes, *, skip_unchanged: bool = False) -> None:
    """Write ``data`` atomically; ``skip_unchanged`` leaves an identical file untouched (its
    modification time stays, which keeps regenerated project files quiet in ``git status``)."""
    path = Path(path)
    if skip_unchanged and path.is_file() and path.read_bytes() == data:
        return
    atomic_write(path, lambda tmp: tmp.write_bytes(data))


def write_text(path: Path | str, text: str) -> None:
    """Write UTF-8 text atomically."""
    write_bytes(path, text.encode("utf-8"))


def json_safe(value: Any) -> Any:
    """Plain JSON/YAML data: numpy scalars to Python numbers, tuples to lists, NaN/inf to None."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def write_json(path: Path | str, data: Any) -> None:
    """Pretty JSON (sorted keys, NaN as null), atomically."""
    write_text(path, json.dumps(json_safe(data), indent=2, sort_keys=True) + "\n")


def write_yaml(path: Path | str, data: Any) -> None:
    """YAML in insertion order, atomically."""
    import yaml

    write_text(path, yaml.safe_dump(json_safe(data), sort_keys=False))


def write_table(path: Path | str, frame) -> None:
    """A pandas DataFrame as Parquet (no index), atomically."""
    atomic_write(path, lambda tmp: frame.to_parquet(tmp, index=False))


def write_folder(out: Path | str, files: Mapping[str, bytes], *, replace: bool = False) -> None:
    """Write ``files`` (relative path -> bytes) as the folder ``out``: built in a temporary
    sibling and renamed into place; an existing ``out`` is replaced whole only if ``replace``
    (``FileExistsError`` otherwise; ``NotADirectoryError`` if it is a file)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{out} exists and is not a folder")
    if out.exists() and not replace:
        raise FileExistsError(f"{out} already exists")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        for rel, data in files.items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / rel).write_bytes(data)
            os.chmod(tmp / rel, FILE_MODE)
        os.chmod(tmp, FOLDER_MODE)
        move_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def move_into_place(built: Path, out: Path) -> None:
    """Rename the finished folder ``built`` to ``out``, replacing an existing ``out`` whole
    (the old one is moved aside first and deleted after the rename). A signal between the two
    renames is held until both are done (``signals.deferred``): ``out`` is never missing."""
    from sumo_uasmpc import signals

    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
        with signals.deferred():
            os.replace(out, old / "x")
            os.replace(built, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(built, out)


class FileLocked(OSError):
    """The lock file is held by another process; ``holder`` is its pid as written ('?' unknown)."""

    def __init__(self, path: Path, holder: str) -> None:
        self.path, self.holder = path, holder
        super().__init__(f"{path}: held by pid {holder}")


def take_lock(path: Path | str) -> int:
    """Take the exclusive ``flock`` of the lock file ``path`` (created, holding this pid) and
    return its descriptor for :func:`release_lock`; ``FileLocked`` if another process holds it.
    The kernel releases it when the holder dies; the file itself is removed on release."""
    path = Path(path)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, FILE_MODE)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise FileLocked(path, holder) from None
        # a releasing holder removes the file before unlocking it: lock the file that is there now
        try:
            current = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            current = False
        if current:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            return fd
        os.close(fd)


def release_lock(fd: int, path: Path | str) -> None:
    """Remove the lock file and release the lock taken by :func:`take_lock`."""
    Path(path).unlink(missing_ok=True)  # before releasing: a waiting process then locks a new file
    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)

