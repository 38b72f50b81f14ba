"""The exception hierarchy of sfm-face.

Every error a user can cause is one of these; the CLI turns them into one line and an exit code.
Messages name the value, the constraint and the fix.
"""

from __future__ import annotations


class SfmFaceError(Exception):
    """Base class of all errors sfm-face raises on purpose."""

    exit_code: int = 1


class InputError(SfmFaceError):
    """Bad input data: missing, unreadable or unusable files."""

    exit_code = 2


class ConfigError(SfmFaceError):
    """An invalid option or configuration value."""

    exit_code = 3


class ReconstructionError(SfmFaceError):
    """The data was readable but the reconstruction could not be made from it."""

    exit_code = 4


class StorageError(SfmFaceError):
    """The machine refused a write: the disk is full, the folder is read-only, a file-size limit."""

    exit_code = 6


class WorkspaceBusyError(SfmFaceError):
    """The workspace is held by another sfm-face run."""

    exit_code = 6


def write_failed(path: object, what: str, *, missing_bytes: int = 0) -> StorageError:
    """The error of a write that did not finish (a library that reports only False, or a short file): with the free space."""
    import shutil
    from pathlib import Path

    folder = Path(str(path)).parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        free = -1
    if 0 <= free < max(missing_bytes, 1) + (1 << 20):
        why = f"the disk is full ({free // 1024} KiB free): free space and run the same command again (finished stages are kept)"
    else:
        why = ("the system refused the rest (a read-only folder or a file-size limit, `ulimit -f`?): fix it and run the same "
               "command again (finished stages are kept)")
    return StorageError(f"{path}: could not write {what}; {why}")
