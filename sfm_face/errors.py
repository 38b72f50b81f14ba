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
