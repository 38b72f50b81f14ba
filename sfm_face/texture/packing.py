"""Packing the atlas's pieces (charts or their tiles): column profiles and a "Tetris" placement, compiled (numba).

Every piece is described on a grid of square blocks by its **column profile**: in each of its columns, the first
and the last row its triangles reach (exactly: where the triangle's edges cross the column, not its bounding box),
grown by the padding on all sides; a column it does not reach is empty. Pieces are placed from the top of the atlas,
tallest first (ties: wider first, then lower index): the **horizon** is the first free row of every column; a piece
goes where its lowest row ends highest (ties: the least space wasted between the horizon and its upper profile,
then leftmost), and the horizon drops below its lower profile; a column the piece leaves empty stays open to the
pieces after it (after the "Tetris" packing of Levy et al. 2002, sec. 5; their least-waste choice alone packed
Spot's 375 charts into twice the height).

Both loops are compiled with numba (serial: the same input gives the same placement); everything is integer
arithmetic on the block grid except the crossing rows, computed in float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np
from numpy.typing import NDArray

EMPTY = 1 << 40  # first row of an empty column


@dataclass(frozen=True, kw_only=True)
class Profiles:
    """The pieces to pack as column profiles on a grid of blocks (padding included)."""

    width: NDArray[np.int64]  # (N,) columns of each piece
    height: NDArray[np.int64]  # (N,) rows
    start: NDArray[np.int64]  # (N + 1,) offset of each piece's first column in top / bottom
    top: NDArray[np.int64]  # (sum width,) first occupied row of each column, EMPTY for an empty column
    bottom: NDArray[np.int64]  # (sum width,) last occupied row, -1 for an empty column


def profiles(piece: NDArray[np.int64], local: NDArray[np.float64], extent: NDArray[np.float64], pad: int,
             extra: tuple[int, int] | None) -> Profiles:
    """Column profiles of the pieces (see module docstring).

    Args:
        piece: (n,) piece of each face to pack.
        local: (n, 3, 2) the faces' corners in block units, relative to their piece's lowest corner.
        extent: (N, 2) width and height of each piece in block units.
        pad: blocks of padding on every side.
        extra: a full rectangle of (width, height) blocks appended as piece N (the unseen faces' cells), or None.
    Returns:
        The profiles.
    """
    width = np.floor(extent[:, 0] + 1e-9).astype(np.int64) + 1 + 2 * pad
    height = np.floor(extent[:, 1] + 1e-9).astype(np.int64) + 1 + 2 * pad
    if extra is not None:
        width = np.r_[width, extra[0] + 2 * pad]
        height = np.r_[height, extra[1] + 2 * pad]
    start = np.r_[0, np.cumsum(width)].astype(np.int64)
    top = np.full(int(start[-1]), EMPTY, np.int64)
    bottom = np.full(int(start[-1]), -1, np.int64)
    _face_columns(piece.astype(np.int64), np.ascontiguousarray(local, np.float64), start, pad, top, bottom)
    N = len(extent)
    if extra is not None:
        cols = np.arange(start[N] + pad, start[N + 1] - pad)
        top[cols], bottom[cols] = pad, height[N] - 1 - pad
    if pad:
        top, bottom = _grow(top, bottom, start, pad)
    return Profiles(width=width, height=height, start=start, top=top, bottom=bottom)


@nb.njit(cache=True)
def _face_columns(piece: NDArray[np.int64], local: NDArray[np.float64], start: NDArray[np.int64], pad: int,
                  top: NDArray[np.int64], bottom: NDArray[np.int64]) -> None:
    """For every face and every column it reaches, the rows of its edges inside the column (min, max) into the
    piece's profile."""
    for f in range(piece.shape[0]):
        x0 = min(local[f, 0, 0], local[f, 1, 0], local[f, 2, 0])
        x1 = max(local[f, 0, 0], local[f, 1, 0], local[f, 2, 0])
        for c in range(int(np.floor(x0)), int(np.floor(x1)) + 1):
            lo_x, hi_x = float(c), float(c + 1)
            ymin, ymax = np.inf, -np.inf
            for e in range(3):
                xa, ya = local[f, e, 0], local[f, e, 1]
                xb, yb = local[f, (e + 1) % 3, 0], local[f, (e + 1) % 3, 1]
                elo, ehi = min(xa, xb), max(xa, xb)
                if ehi < lo_x or elo > hi_x:
                    continue
                if xb == xa:
                    ylo, yhi = min(ya, yb), max(ya, yb)
                else:
                    s = (yb - ya) / (xb - xa)
                    ua = ya + s * (max(lo_x, elo) - xa)
                    ub = ya + s * (min(hi_x, ehi) - xa)
                    ylo, yhi = min(ua, ub), max(ua, ub)
                ymin = min(ymin, ylo)
                ymax = max(ymax, yhi)
            if ymax < ymin:
                continue
            col = start[piece[f]] + c + pad
            r0 = int(np.floor(ymin)) + pad
            r1 = int(np.floor(ymax)) + pad
            if r0 < top[col]:
                top[col] = r0
            if r1 > bottom[col]:
                bottom[col] = r1


@nb.njit(cache=True)
def _grow(top: NDArray[np.int64], bottom: NDArray[np.int64], start: NDArray[np.int64], pad: int
          ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Every column's run grown by ``pad`` blocks up and down and into ``pad`` columns either side (same piece)."""
    t = np.full(top.shape[0], EMPTY, np.int64)
    b = np.full(top.shape[0], -1, np.int64)
    for i in range(start.shape[0] - 1):
        for c in range(start[i], start[i + 1]):
            for d in range(max(start[i], c - pad), min(start[i + 1], c + pad + 1)):
                if bottom[d] >= 0:
                    t[c] = min(t[c], top[d] - pad)
                    b[c] = max(b[c], bottom[d] + pad)
    return t, b


def horizon_pack(prof: Profiles, columns: int, *, turn: bool = True) -> tuple[NDArray[np.int64], NDArray[np.bool_], int]:
    """Place the pieces in a strip ``columns`` wide (see module docstring).

    Args:
        prof: the pieces.
        columns: strip width in blocks.
        turn: also try every piece turned by 180 degrees and keep the better placement.
    Returns:
        (N, 2) top-left block (column, row) of each piece, (N,) which pieces are turned, and the rows the packing
        takes (EMPTY when a piece is wider than the strip).
    """
    order = np.lexsort((-prof.width, -prof.height)).astype(np.int64)
    pos = np.zeros((len(prof.width), 2), np.int64)
    turned = np.zeros(len(prof.width), np.bool_)
    rows = _place(prof.width, prof.height, prof.start, prof.top, prof.bottom, order, columns, turn, pos, turned)
    return pos, turned, int(rows)


@nb.njit(cache=True)
def _best_x(horizon: NDArray[np.int64], t: NDArray[np.int64], b: NDArray[np.int64], columns: int
            ) -> tuple[int, int, int, int]:
    """(bottom, waste, x, y) of the best place of a piece with column profile (t, b) under ``horizon``."""
    w = t.shape[0]
    bmax = -1
    for j in range(w):
        bmax = max(bmax, b[j])
    best_bot, best_waste, best_x, best_y = EMPTY, EMPTY, 0, 0
    for x in range(columns - w + 1):
        y = 0
        over = False
        for j in range(w):
            if b[j] >= 0:
                y = max(y, horizon[x + j] - t[j])
                if y + bmax > best_bot:
                    over = True
                    break
        if over:
            continue
        waste = 0
        for j in range(w):
            if b[j] >= 0:
                waste += y + t[j] - horizon[x + j]
        if y + bmax < best_bot or waste < best_waste:
            best_bot, best_waste, best_x, best_y = y + bmax, waste, x, y
    return best_bot, best_waste, best_x, best_y


@nb.njit(cache=True)
def _place(width: NDArray[np.int64], height: NDArray[np.int64], start: NDArray[np.int64], top: NDArray[np.int64],
           bottom: NDArray[np.int64], order: NDArray[np.int64], columns: int, turn: bool, pos: NDArray[np.int64],
           turned: NDArray[np.bool_]) -> int:
    horizon = np.zeros(columns, np.int64)
    for i in order:
        w = width[i]
        if w > columns:
            return EMPTY
        t = top[start[i] : start[i] + w].copy()
        b = bottom[start[i] : start[i] + w].copy()
        bot, waste, x, y = _best_x(horizon, t, b, columns)
        if turn:  # the piece turned by 180 degrees: columns reversed, rows mirrored
            tt = np.full(w, EMPTY, np.int64)
            bt = np.full(w, -1, np.int64)
            for j in range(w):
                if b[w - 1 - j] >= 0:
                    tt[j] = height[i] - 1 - b[w - 1 - j]
                    bt[j] = height[i] - 1 - t[w - 1 - j]
            bot2, waste2, x2, y2 = _best_x(horizon, tt, bt, columns)
            if bot2 < bot or (bot2 == bot and waste2 < waste):
                bot, waste, x, y = bot2, waste2, x2, y2
                t, b = tt, bt
                turned[i] = True
        pos[i, 0] = x
        pos[i, 1] = y
        for j in range(w):
            if b[j] >= 0:
                horizon[x + j] = y + b[j] + 1
    rows = 0
    for c in range(columns):
        rows = max(rows, horizon[c])
    return rows
