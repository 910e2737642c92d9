"""The run folder guarantee: a run folder always holds one whole run, or is left as it was.

``run_folder(out, replace=...)`` is the context ``run_episode`` writes through:

1. ``out`` is checked before any work starts (:func:`check_run_out`): it must be a new or empty
   folder, or hold a run and ``replace`` be given; never a file, never a non-empty folder that
   holds something else (``--force`` must not be able to delete a folder that is not a run);
   its parent must be writable (the finished folder is renamed into it).
2. A lock beside it (``.<name>.lock``, ``flock``, holding the writer's pid) refuses a second
   writer of the same folder; it is released and removed when the writer ends, and the kernel
   releases it when the writer dies.
3. What a killed writer of the same folder left (``.<name>.part-*``) is removed.
4. The episode writes into a staging folder ``.<name>.part-<random suffix>`` (made by
   ``tempfile.mkdtemp``) beside ``out``; its temporary files (generated traffic) live in the
   staging folder's ``work/`` and never in the system's temporary folder.
5. ``commit()`` removes ``work/``, then renames the staging folder to ``out`` whole (an old run
   is moved aside first and deleted after the rename). It refuses when a signal is pending, so a
   stopped run never replaces anything.

Leaving the context without ``commit()`` (an error, Ctrl-C) removes the staging folder, the lock
and any parent folder it created: ``out`` is untouched and nothing new remains.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator, Optional

from sumo_uasmpc import signals
from sumo_uasmpc.files import (FOLDER_MODE, FileLocked, OutputPathError, check_output_dir, move_into_place,
                               release_lock, take_lock, write_bytes)

__all__ = ["RUN_FILES", "RunFolder", "check_run_out", "holds_run", "remove_leftovers", "run_folder"]

#: Files that only a run writes: a folder holding one of them holds a run.
RUN_FILES = ("summary.json", "config.yaml", "scenario.yaml", "steps.parquet", "agents.parquet",
             "predictions.parquet", "plans.parquet")
#: Generated files kept with the run (relative to the run folder).
ROUTES_DIR = "routes"


def holds_run(folder: Path) -> bool:
    """Whether ``folder`` holds (a part of) a run."""
    return any((Path(folder) / name).exists() for name in RUN_FILES)


def check_run_out(out: Path | str, replace: bool = False, option: str = "--out") -> Path:
    """Raise ``OutputPathError`` (one line) unless ``out`` can receive a run (see the module
    docstring); returns it absolute. Creates nothing."""
    out = check_output_dir(out, option)
    check_output_dir(out.parent, option)  # the finished folder is renamed into its parent
    if out.is_dir() and any(out.iterdir()):
        if not holds_run(out):
            raise OutputPathError(out, option, "is a folder that holds no run: give a new or empty folder")
        if not replace:
            raise OutputPathError(out, option, "already holds a run: pass --force to replace it, or give "
                                               "another folder")
    return out


class RunFolder:
    """A run being written (see the module docstring): ``files`` the staging folder (None when
    there is no output folder), ``work`` the folder for the episode's temporary files."""

    def __init__(self, out: Optional[Path], files: Optional[Path], work: Path, replace: bool,
                 option: str) -> None:
        self.out, self.files, self.work = out, files, work
        self._replace, self._option = replace, option
        self.committed = False

    def keep(self, path: Path | str) -> str:
        """A file the run used, as the run folder names it: a generated file of ``work`` is
        copied into the run folder (``routes/<name>``) and named relative to it; any other
        file keeps its path."""
        path = Path(path)
        if self.files is None or not path.is_relative_to(self.work):
            return str(path)
        rel = Path(ROUTES_DIR) / path.name
        write_bytes(self.files / rel, path.read_bytes())
        return rel.as_posix()

    def commit(self) -> None:
        """Move the finished run into place (see the module docstring)."""
        if self.files is None or self.out is None:
            return
        signals.raise_pending()  # a signal arrived during the run: it is not a result
        shutil.rmtree(self.work, ignore_errors=True)
        if self.out.is_dir() and any(self.out.iterdir()) and not (self._replace and holds_run(self.out)):
            # written by someone who ignores the lock since the check at the start
            raise OutputPathError(self.out, self._option, "was filled by another writer during the run")
        os.chmod(self.files, FOLDER_MODE)
        move_into_place(self.files, self.out)
        self.committed = True


def _lock(out: Path, option: str) -> tuple[int, Path]:
    """Take the exclusive lock of ``out`` (``.<name>.lock`` beside it)."""
    path = out.parent / f".{out.name}.lock"
    try:
        return take_lock(path), path
    except FileLocked as exc:
        raise OutputPathError(out, option, f"another run (pid {exc.holder}) is writing into this folder") from None


def _make_parents(folder: Path) -> list[Path]:
    """Create ``folder`` and its missing parents; return the ones created, outermost first."""
    missing = []
    while not folder.exists():
        missing.append(folder)
        folder = folder.parent
    for f in reversed(missing):
        f.mkdir(exist_ok=True)
    return list(reversed(missing))


def remove_leftovers(out: Path | str, lock: bool = False) -> None:
    """Delete the staging folders (and a replaced run moved aside, ``files.move_into_place``) a
    killed writer of ``out`` left (call with the lock held), and with ``lock`` its lock file
    too (only when the writer is known to be dead: a sweep that killed its worker)."""
    out = Path(out)
    for part in [*out.parent.glob(f".{out.name}.part-*"), *out.parent.glob(f".{out.name}.old.*")]:
        shutil.rmtree(part, ignore_errors=True)
    if lock:
        (out.parent / f".{out.name}.lock").unlink(missing_ok=True)


@contextlib.contextmanager
def run_folder(out: Optional[Path | str], replace: bool = False, option: str = "--out") -> Iterator[RunFolder]:
    """The context a run is written through (see the module docstring). With ``out=None``
    nothing is written and ``work`` is a temporary folder of the system."""
    if out is None:
        with tempfile.TemporaryDirectory(prefix="sumo_uasmpc_") as tmp:
            yield RunFolder(None, None, Path(tmp), replace, option)
        return
    out = check_run_out(out, replace, option)
    created = _make_parents(out.parent)
    try:
        fd, lock_path = _lock(out, option)
        try:
            remove_leftovers(out)
            check_run_out(out, replace, option)  # again under the lock: a writer may just have finished
            files = Path(tempfile.mkdtemp(prefix=f".{out.name}.part-", dir=out.parent))
            folder = RunFolder(out, files, files / "work", replace, option)
            try:
                folder.work.mkdir()
                yield folder
            finally:
                if not folder.committed:
                    shutil.rmtree(files, ignore_errors=True)
        finally:
            release_lock(fd, lock_path)
    except BaseException:
        for f in reversed(created):  # nothing new remains: only folders this run created, if empty
            with contextlib.suppress(OSError):
                f.rmdir()
        raise
