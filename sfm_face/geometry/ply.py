"""PLY files whole or not at all: the size a binary PLY's header promises, checked after every write and before every read.

Open3D reports success for a PLY it could not finish (a full disk) and reads half a file with a
message on stderr only; these checks make a truncated PLY an error (issue "One owner for the
workspace", defect 2).
"""

from __future__ import annotations

from pathlib import Path

from sfm_face.errors import InputError, write_failed

#: Bytes of each PLY scalar type.
_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
          "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def expected_size(path: Path) -> int | None:
    """The file size a binary PLY's header promises (faces counted as triangles), or None (ASCII, or lists other than faces).

    Raises:
        InputError: not a PLY (no ``ply`` magic or no ``end_header``).
    """
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY file (no header); rerun the stage that wrote it")
    lines = head[:end].decode("ascii", errors="replace").split("\n")
    if not any(ln.startswith("format binary") for ln in lines):
        return None
    size = end + len(b"end_header\n")
    count, row = 0, 0
    for ln in lines + ["element end 0"]:
        parts = ln.split()
        if not parts:
            continue
        if parts[0] == "element":
            size += count * row
            count, row = int(parts[2]), 0
        elif parts[0] == "property" and parts[1] == "list":
            if len(parts) < 5 or parts[1:2] != ["list"]:
                return None
            row += _SIZES[parts[2]] + 3 * _SIZES[parts[3]]  # triangles: the count, then 3 indices
        elif parts[0] == "property":
            if parts[1] not in _SIZES:
                return None
            row += _SIZES[parts[1]]
    return size


def check_ply(path: Path, *, fix: str = "rerun the stage that wrote it", written: bool = False, shown: Path | None = None) -> Path:
    """Raise when the binary PLY at ``path`` is shorter (or longer) than its header says.

    ``written``: ``path`` was just written (a short file means the machine refused the rest: StorageError);
    ``shown``: the path the message names (the final name of a temporary file).

    Raises:
        InputError: missing, not a PLY, or truncated; ``fix`` ends the message.
        StorageError: ``written`` and the file is short or has no header.
    """
    path = Path(path)
    name = shown or path
    if not path.is_file():
        if written:
            raise write_failed(name, "the PLY")
        raise InputError(f"{path}: no such file; {fix}")
    try:
        want = expected_size(path)
    except InputError:
        if written:
            raise write_failed(name, "the PLY") from None
        raise
    have = path.stat().st_size
    if want is not None and have != want:
        if written:
            raise write_failed(name, f"the PLY ({have} of {want} bytes)", missing_bytes=want - have)
        raise InputError(f"{path}: truncated PLY ({have} of the {want} bytes its header promises; a full disk?); {fix}")
    return path


__all__ = ["check_ply", "expected_size"]
