"""The `--scale` values (``board:``, ``distance:``, ``known:``, ``none``) and the ChArUco board they name.

A leaf: it imports nothing of ours but errors, so the synthetic renderer (``sfm-face synth --board``) and the
scale stage read one grammar and build one board.

Grammar (docs/scale.md)::

    board:charuco,SQUARES_X,SQUARES_Y,SQUARE_MM,MARKER_MM[,DICT]   a printed ChArUco board seen by 2+ phones
    distance:A,B,MM                                              the distance between the lenses of two phones
    known:MM                                                     between the two points of --scale-points P.json
    none                                                         drop WS/scale.json: the model stays unscaled
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

from sfm_face.errors import ConfigError

#: The dictionary of a board spec that names none (the issue's example, ``board:charuco,5,7,30,22,DICT_5X5_100``).
DEFAULT_DICTIONARY = "DICT_5X5_100"

_BOARD_FORM = "board:charuco,SQUARES_X,SQUARES_Y,SQUARE_MM,MARKER_MM[,DICT] (e.g. board:charuco,5,7,30,22,DICT_5X5_100)"
_FORMS = f"{_BOARD_FORM}, distance:A,B,MM (e.g. distance:phone1,phone3,1200), known:MM (with --scale-points P.json) or none"


class ScaleKind(enum.StrEnum):
    """Where the millimetres come from."""

    BOARD = "board"  # a printed ChArUco board: its corners triangulated by the registered cameras
    DISTANCE = "distance"  # the measured distance between two phones (camera centres)
    KNOWN = "known"  # the measured distance between two points given in a JSON file
    NONE = "none"  # no scale: WS/scale.json is removed


@dataclass(frozen=True, kw_only=True)
class BoardSpec:
    """A ChArUco board as printed: squares and markers in millimetres (OpenCV's ``cv2.aruco.CharucoBoard``)."""

    squares_x: int  # squares along the board's width (OpenCV's size[0]); 3 or more
    squares_y: int  # squares along its height (size[1]); 3 or more
    square_mm: float  # side of one chessboard square, millimetres, as measured on the print
    marker_mm: float  # side of one ArUco marker inside a white square, millimetres (< square_mm)
    dictionary: str = DEFAULT_DICTIONARY  # OpenCV's predefined dictionary, e.g. DICT_5X5_100, DICT_4X4_50

    def __post_init__(self) -> None:
        text = self.text
        for name in ("squares_x", "squares_y"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 3:
                raise ConfigError(f"board {text}: {name.upper()} {v!r} must be a whole number of 3 or more squares; count the "
                                  "squares along each side of the printed board")
        for name in ("square_mm", "marker_mm"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"board {text}: {name.upper()} {v!r} must be a positive length in millimetres; measure it on the print")
        if self.marker_mm >= self.square_mm:
            raise ConfigError(f"board {text}: MARKER_MM {self.marker_mm:g} must be smaller than SQUARE_MM {self.square_mm:g} "
                              "(the marker sits inside a square); check the order SQUARE_MM,MARKER_MM")
        markers = aruco_dictionary(self.dictionary, where=f"board {text}").bytesList.shape[0]
        need = self.squares_x * self.squares_y // 2
        if need > markers:
            raise ConfigError(f"board {text}: a {self.squares_x}x{self.squares_y} board needs {need} markers, {self.dictionary} "
                              f"has {markers}; name the dictionary the board was printed with (e.g. DICT_5X5_100, DICT_6X6_250)")

    @property
    def text(self) -> str:
        """``charuco,5,7,30,22,DICT_5X5_100``: the spec as written (the dictionary always named)."""
        return f"charuco,{self.squares_x},{self.squares_y},{self.square_mm:g},{self.marker_mm:g},{self.dictionary}"

    @property
    def width_mm(self) -> float:
        """Width of the squares' area (the board without its paper margin), millimetres."""
        return self.squares_x * self.square_mm

    @property
    def height_mm(self) -> float:
        """Height of the squares' area, millimetres."""
        return self.squares_y * self.square_mm

    def board(self) -> Any:
        """The ``cv2.aruco.CharucoBoard``, in millimetres: its object points are the corners' board coordinates (mm),
        x along the width, y down the height, z = 0; the origin at the squares' top-left corner."""
        import cv2

        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), float(self.square_mm), float(self.marker_mm),
                                      aruco_dictionary(self.dictionary, where=f"board {self.text}"))


@dataclass(frozen=True, kw_only=True)
class ScaleSpec:
    """One parsed `--scale` value."""

    kind: ScaleKind  # board, distance, known or none
    board: BoardSpec | None = None  # kind board: the printed board
    a: str = ""  # kind distance: the first phone (image name, its stem, or a phone folder)
    b: str = ""  # kind distance: the second phone
    mm: float = 0.0  # kind distance / known: the measured distance, millimetres

    @property
    def source(self) -> str:
        """The canonical text of the spec (``scale.json``'s ``source``): ``board:charuco,5,7,30,22,DICT_5X5_100``."""
        if self.kind is ScaleKind.BOARD and self.board is not None:
            return f"board:{self.board.text}"
        if self.kind is ScaleKind.DISTANCE:
            return f"distance:{self.a},{self.b},{self.mm:g}"
        if self.kind is ScaleKind.KNOWN:
            return f"known:{self.mm:g}"
        return "none"


def aruco_dictionary(name: str, *, where: str = "board") -> Any:
    """OpenCV's predefined ArUco dictionary called ``name`` (``DICT_5X5_100``; the ``DICT_`` prefix may be left out).

    Raises:
        ConfigError: no such dictionary, with the names OpenCV knows.
    """
    import cv2

    key = name.strip().upper()
    key = key if key.startswith("DICT_") else f"DICT_{key}"
    value = getattr(cv2.aruco, key, None)
    if not isinstance(value, int):
        known = sorted(k for k in dir(cv2.aruco) if k.startswith("DICT_"))
        raise ConfigError(f"{where}: {name!r} is not an OpenCV ArUco dictionary; use one of {', '.join(known)}")
    return cv2.aruco.getPredefinedDictionary(value)


def _mm(text: str, what: str, value: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ConfigError(f"--scale {value!r}: {what} {text!r} is not a number; give millimetres, e.g. 1200") from None
    if not math.isfinite(v) or v <= 0:
        raise ConfigError(f"--scale {value!r}: {what} {text!r} must be a positive length in millimetres")
    return v


def parse_board(text: str, *, option: str = "--scale") -> BoardSpec:
    """``charuco,SQUARES_X,SQUARES_Y,SQUARE_MM,MARKER_MM[,DICT]`` (a leading ``board:`` is allowed) to a :class:`BoardSpec`.

    Raises:
        ConfigError: a malformed value, naming it and the form.
    """
    value = text.strip()
    body = value[len("board:"):] if value.lower().startswith("board:") else value
    parts = [p.strip() for p in body.split(",")]
    if parts[0].lower() != "charuco" or len(parts) not in (5, 6):
        raise ConfigError(f"{option} {text!r}: give {_BOARD_FORM}")
    try:
        sx, sy = int(parts[1]), int(parts[2])
    except ValueError:
        raise ConfigError(f"{option} {text!r}: SQUARES_X and SQUARES_Y must be whole numbers; give {_BOARD_FORM}") from None
    try:
        square, marker = float(parts[3]), float(parts[4])
    except ValueError:
        raise ConfigError(f"{option} {text!r}: SQUARE_MM and MARKER_MM must be numbers (millimetres); give {_BOARD_FORM}") from None
    dictionary = parts[5] if len(parts) == 6 else DEFAULT_DICTIONARY
    key = dictionary.upper()
    return BoardSpec(squares_x=sx, squares_y=sy, square_mm=square, marker_mm=marker,
                     dictionary=key if key.startswith("DICT_") else f"DICT_{key}")


def parse_scale(text: str) -> ScaleSpec:
    """A `--scale` value to a :class:`ScaleSpec` (grammar in the module docstring).

    Raises:
        ConfigError: a malformed value, naming it and the accepted forms.
    """
    value = text.strip()
    kind, sep, rest = value.partition(":")
    kind = kind.strip().lower()
    if kind == "none" and not sep:
        return ScaleSpec(kind=ScaleKind.NONE)
    if not sep or not rest.strip():
        raise ConfigError(f"--scale {text!r}: give {_FORMS}")
    if kind == "board":
        return ScaleSpec(kind=ScaleKind.BOARD, board=parse_board(rest))
    if kind == "distance":
        parts = [p.strip() for p in rest.split(",")]
        if len(parts) != 3 or not parts[0] or not parts[1]:
            raise ConfigError(f"--scale {text!r}: give distance:A,B,MM (two phones: image names, stems or phone folders, and "
                              "the distance between their lenses in millimetres), e.g. distance:phone1,phone3,1200")
        if parts[0] == parts[1]:
            raise ConfigError(f"--scale {text!r}: A and B are the same phone; give two different phones")
        return ScaleSpec(kind=ScaleKind.DISTANCE, a=parts[0], b=parts[1], mm=_mm(parts[2], "MM", text))
    if kind == "known":
        parts = [p.strip() for p in rest.split(",")]
        if len(parts) != 1:
            raise ConfigError(f"--scale {text!r}: give known:MM (one length; the two points go in --scale-points P.json)")
        return ScaleSpec(kind=ScaleKind.KNOWN, mm=_mm(parts[0], "MM", text))
    raise ConfigError(f"--scale {text!r}: unknown kind {kind!r}; give {_FORMS}")
