"""Pure signal functions of the sync stage: cross-correlation, peak interpolation, offset solve.

Naming: for two recordings a and b, ``delay_ab = local_a(event) - local_b(event)``, the time an
event appears on a's clock minus the time it appears on b's clock. With
``world_time = offset_k + local_time_k`` this is ``offset_b - offset_a``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray
from scipy import fft as sfft


@dataclass(frozen=True, kw_only=True)
class Peak:
    """A correlation peak."""

    lag: float  # lag in samples, sub-sample (x[n] ~ y[n - lag])
    value: float  # correlation at the peak
    psr: float  # peak-to-sidelobe ratio: (peak - mean) / std of the correlation outside the main lobe
    second_ratio: float  # peak / highest value outside the main lobe (>= 1 for a clear peak)


def parabolic_offset(ym1: float, y0: float, yp1: float) -> float:
    """Vertex of the parabola through (-1, ym1), (0, y0), (1, yp1), in [-0.5, 0.5]."""
    den = ym1 - 2.0 * y0 + yp1
    if den >= 0.0 or not np.isfinite(den):
        return 0.0
    return float(np.clip(0.5 * (ym1 - yp1) / den, -0.5, 0.5))


def _peak(corr: NDArray[np.float64], lags: NDArray[np.int64], valid: NDArray[np.bool_], lobe: int) -> Peak:
    c = np.where(valid, corr, -np.inf)
    i = int(np.argmax(c))
    if not np.isfinite(c[i]):
        return Peak(lag=0.0, value=0.0, psr=0.0, second_ratio=0.0)
    d = 0.0
    if 0 < i < len(c) - 1 and np.isfinite(c[i - 1]) and np.isfinite(c[i + 1]):
        d = parabolic_offset(float(c[i - 1]), float(c[i]), float(c[i + 1]))
    side = valid.copy()
    side[max(0, i - lobe) : i + lobe + 1] = False
    if side.sum() < 3:
        return Peak(lag=float(lags[i]) + d, value=float(c[i]), psr=0.0, second_ratio=1.0)
    s = corr[side]
    std = float(s.std())
    psr = (float(c[i]) - float(s.mean())) / std if std > 0 else 0.0
    top = float(s.max())
    ratio = float(c[i]) / top if top > 0 else float("inf")
    return Peak(lag=float(lags[i]) + d, value=float(c[i]), psr=psr, second_ratio=ratio)


def _circular_range(r: NDArray[np.floating], first: int, last: int) -> NDArray[np.floating]:
    """``r[l % len(r)]`` for l = first..last (< len(r) values), by slices (no index array)."""
    n = len(r)
    start = first % n
    count = last - first + 1
    if start + count <= n:
        return r[start : start + count].copy()
    return np.concatenate([r[start:], r[: count - (n - start)]])


def gcc_phat(
    x: NDArray[np.floating],
    y: NDArray[np.floating],
    *,
    min_lag: int,
    max_lag: int,
    lobe: int,
    band: tuple[float, float] | None = None,
    rate: float = 1.0,
    dtype: type[np.floating] = np.float64,
) -> Peak:
    """Generalised cross-correlation with phase transform (Knapp & Carter 1976).

    ``R(l) = IFFT(X Y* / |X Y*|)``: whitening keeps only the phase, so a broadband transient
    (a clap) gives a one-sample-wide peak whatever the room's spectrum; the peak is refined by a
    parabola through its neighbours (sub-sample resolution).

    Args:
        x: (N,) signal a.
        y: (M,) signal b, same sample rate.
        min_lag: Smallest lag searched (samples; may be negative).
        max_lag: Largest lag searched.
        lobe: Half width (samples) of the main lobe excluded from the sidelobe statistics.
        band: (low, high) Hz kept after whitening; None: all frequencies.
        rate: Sample rate in Hz (for ``band``).
        dtype: Precision of the transforms (float32 halves the memory; the whole-track
            transforms take ~40 bytes per sample of ``len(x) + len(y)`` in float64).

    Returns:
        Peak with ``lag`` such that ``x[n] ~ y[n - lag]``.
    """
    n = len(x) + len(y)
    nfft = sfft.next_fast_len(n, real=True)
    xf = sfft.rfft(np.asarray(x, dtype) - np.mean(x, dtype=np.float64).astype(dtype), nfft)
    cross = np.conj(sfft.rfft(np.asarray(y, dtype) - np.mean(y, dtype=np.float64).astype(dtype), nfft))
    cross *= xf
    del xf
    mag = np.abs(cross)
    cross /= np.maximum(mag, max(1e-12 * float(mag.max()), float(np.finfo(mag.dtype).tiny)))  # silence: 0, not 0 / 0
    del mag
    if band is not None:
        freq = sfft.rfftfreq(nfft, 1.0 / rate)
        cross[(freq < band[0]) | (freq > band[1])] = 0.0
        del freq
    r = sfft.irfft(cross, nfft)
    del cross
    lags = np.arange(min_lag, max_lag + 1)
    corr = _circular_range(r, min_lag, max_lag)
    del r
    valid = np.ones(len(lags), dtype=bool)
    return _peak(corr, lags, valid, lobe)


#: Rate (Hz) of the coarse search of :func:`gcc_phat_two_stage`: one envelope sample per ms (48
#: full-rate samples at 48 kHz), so the whole-window correlation is 48x smaller than at full rate.
ENVELOPE_RATE_HZ = 1000.0

#: Samples of ``x`` per segment of the fine, full-rate step of :func:`gcc_phat_two_stage`
#: (0.68 s at 48 kHz: its memory, ~1 MB, is all the fine step needs, whatever the length).
FINE_SEGMENT = 1 << 15


def _frame_powers(x: NDArray[np.floating], hop: int, frame: int, *, frames_per_block: int = 512
                  ) -> Iterator[tuple[int, NDArray[np.float64]]]:
    """(first frame, (F, frame // 2 + 1) power spectra) of Hann-windowed frames ``x[f hop : f hop + frame]``, a block at a time."""
    count = max(0, (len(x) - frame) // hop + 1)
    win = np.hanning(frame)
    for f0 in range(0, count, frames_per_block):
        f1 = min(count, f0 + frames_per_block)
        seg = np.asarray(x[f0 * hop : (f1 - 1) * hop + frame], np.float64)
        yield f0, np.abs(sfft.rfft(sliding_window_view(seg, frame)[::hop] * win, axis=1)) ** 2


def whitened_envelope(x: NDArray[np.floating], *, rate: float, hop: int, band: tuple[float, float] | None = None
                      ) -> NDArray[np.float32]:
    """Energy of ``x`` per ``hop`` samples after whitening by its own mean spectrum: a clap stands out whatever the room's noise colour.

    Two passes over short frames (~5 ms, Hann, a power of two): the mean power spectrum
    ``P(f)`` of the track (every 4th hop), then per frame ``e[m] = sum_f |X_m(f)|^2 / P(f)``
    over the ``band``'s bins. Like PHAT's whitening, every frequency counts by how far it rises
    above its own long-term level, so a transient that is broadband but weak beside a loud
    low-frequency hum still dominates; unlike it, the memory is a block of frames plus the
    output. ``e[m]`` covers ``x[m hop : m hop + frame]``: the same offset for every track.

    Args:
        x: (N,) signal.
        rate: Sample rate in Hz.
        hop: Samples per envelope sample.
        band: (low, high) Hz counted; None: all.

    Returns:
        (max(0, (N - frame) // hop + 1),) float32.
    """
    frame = 1 << max(3, math.ceil(math.log2(max(2 * hop, 0.005 * rate))))
    freq = sfft.rfftfreq(frame, 1.0 / rate)
    keep = np.ones(len(freq), dtype=bool) if band is None else (freq >= band[0]) & (freq <= band[1])
    psd = np.zeros(len(freq))
    used = 0
    for _, p in _frame_powers(x, 4 * hop, frame):
        psd += p.sum(axis=0)
        used += len(p)
    psd /= max(used, 1)
    weight = np.where(keep, 1.0 / np.maximum(psd, 1e-12 * max(float(psd.max()), 1e-30)), 0.0)
    out = np.zeros(max(0, (len(x) - frame) // hop + 1), np.float32)
    for f0, p in _frame_powers(x, hop, frame):
        out[f0 : f0 + len(p)] = p @ weight
    return out


def gcc_phat_segmented(
    x: NDArray[np.floating],
    y: NDArray[np.floating],
    *,
    min_lag: int,
    max_lag: int,
    band: tuple[float, float] | None = None,
    rate: float = 1.0,
    segment: int = FINE_SEGMENT,
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """GCC-PHAT over a short lag range, from a cross spectrum averaged over segments of ``x``.

    Knapp & Carter's (1976) estimate: the cross spectrum ``G = sum_s conj(X_s) Y_s`` of the
    segments ``x_s = x[c : c + P]`` against the part of ``y`` that any lag of the range pairs
    with them (``y[c - max_lag : c - min_lag + P]``), whitened (``G / |G|``) and transformed
    back. Without the whitening this is exactly ``sum_n x[n] y[n - lag]`` (overlap-save, no
    wrap-around within the range); memory is one segment's transforms whatever the length.

    Args:
        x: (N,) signal a.
        y: (M,) signal b, same rate.
        min_lag: Smallest lag (samples).
        max_lag: Largest lag; the range should be short (a few ms) against ``segment``.
        band: (low, high) Hz kept after whitening; None: all.
        rate: Sample rate in Hz (for ``band``).
        segment: Samples of ``x`` per segment (P).

    Returns:
        (L,) lags ``min_lag..max_lag`` and (L,) correlation; ``x[n] ~ y[n - lag]`` peaks.
    """
    span = max_lag - min_lag
    nfft = sfft.next_fast_len(segment + span, real=True)
    mx = float(np.mean(x, dtype=np.float64))
    my = float(np.mean(y, dtype=np.float64))
    g = np.zeros(nfft // 2 + 1, np.complex128)
    for c in range(0, len(x), segment):
        xs = np.asarray(x[c : c + segment], np.float64) - mx
        y0, y1 = c - max_lag, c - min_lag + len(xs)
        if y1 <= 0 or y0 >= len(y):
            continue
        ys = np.zeros(y1 - y0)
        ys[max(0, -y0) : min(len(y), y1) - y0] = np.asarray(y[max(0, y0) : min(len(y), y1)], np.float64) - my
        g += np.conj(sfft.rfft(xs, nfft)) * sfft.rfft(ys, nfft)
    mag = np.abs(g)
    g /= np.maximum(mag, 1e-12 * max(float(mag.max()), 1e-30))
    if band is not None:
        freq = sfft.rfftfreq(nfft, 1.0 / rate)
        g[(freq < band[0]) | (freq > band[1])] = 0.0
    r = sfft.irfft(g, nfft)
    lags = np.arange(min_lag, max_lag + 1)
    return lags, r[max_lag - lags]


def gcc_phat_two_stage(
    x: NDArray[np.floating],
    y: NDArray[np.floating],
    *,
    min_lag: int,
    max_lag: int,
    band: tuple[float, float] | None = None,
    rate: float,
    lobe_s: float = 0.002,
    envelope_rate: float = ENVELOPE_RATE_HZ,
    segment: int = FINE_SEGMENT,
) -> Peak:
    """GCC-PHAT whose memory does not follow the tracks' full-rate length: envelope search, then full-rate refinement.

    1. Coarse: :func:`gcc_phat` (float32) of the two tracks' :func:`whitened_envelope` (one
       sample per ms) over the whole lag window. Its peak-to-sidelobe statistics over the whole
       window are the confidence (``psr``, ``second_ratio``): the same measure as before, on a
       correlation whose noise-only PSR is the same ~5 (``sqrt(2 ln L)`` of L lags) and whose
       peak is higher for a clap (the whitened envelope keeps its high-frequency energy).
    2. Fine: :func:`gcc_phat_segmented` of the full-rate tracks over +-4 envelope samples (at
       least +-2 lobes) around the coarse lag, and a parabola through its highest sample:
       the sub-sample ``lag`` and ``value``.

    Memory: the envelopes and their transforms (~20 bytes per ms of both tracks: 120 s -> ~5 MB,
    against ~1 GB for :func:`gcc_phat` of 120 s tracks at 48 kHz in float64) plus one block of
    frames and one segment.

    Args:
        x: (N,) signal a.
        y: (M,) signal b, same rate.
        min_lag: Smallest lag searched (samples at ``rate``).
        max_lag: Largest lag searched.
        band: (low, high) Hz kept (envelope bins; after whitening in the fine step).
        rate: Sample rate in Hz.
        lobe_s: Half width of the main lobe excluded from the sidelobe statistics, seconds.
        envelope_rate: Envelope samples per second of the coarse step.
        segment: Samples per segment of the fine step.

    Returns:
        Peak: ``lag`` (full-rate samples, sub-sample) and ``value`` from the fine step,
        ``psr`` and ``second_ratio`` from the coarse one; ``x[n] ~ y[n - lag]``.
    """
    hop = max(1, round(rate / envelope_rate))
    lobe = max(2, int(lobe_s * rate))
    xe = whitened_envelope(x, rate=rate, hop=hop, band=band)
    ye = whitened_envelope(y, rate=rate, hop=hop, band=band)
    if hop == 1 or min(len(xe), len(ye)) < 16:  # too short for an envelope: the whole-track transform is small
        return gcc_phat(x, y, min_lag=min_lag, max_lag=max_lag, lobe=lobe, band=band, rate=rate)
    coarse = gcc_phat(xe, ye, min_lag=math.floor(min_lag / hop), max_lag=math.ceil(max_lag / hop),
                      lobe=max(2, round(lobe_s * rate / hop)), dtype=np.float32)
    del xe, ye
    centre = round(coarse.lag * hop)
    half = max(4 * hop, 2 * lobe)
    lo, hi = max(min_lag, centre - half), min(max_lag, centre + half)
    if (coarse.psr == 0.0 and coarse.value == 0.0) or hi - lo < 2:  # no peak (silence), or at the window's edge
        return Peak(lag=float(min(max(centre, min_lag), max_lag)), value=coarse.value, psr=coarse.psr, second_ratio=coarse.second_ratio)
    lags, corr = gcc_phat_segmented(x, y, min_lag=lo, max_lag=hi, band=band, rate=rate, segment=segment)
    fine = _peak(corr, lags, np.ones(len(lags), dtype=bool), lobe)
    return Peak(lag=fine.lag, value=fine.value, psr=coarse.psr, second_ratio=coarse.second_ratio)


@dataclass(frozen=True, kw_only=True)
class Solution:
    """Offsets solved from pairwise delays."""

    offsets: NDArray[np.float64]  # (N,) seconds, offsets[0] = 0
    weights: NDArray[np.float64]  # (P,) final weight of each pair (0: rejected)
    residuals: NDArray[np.float64]  # (P,) delay - (offset_b - offset_a), seconds


def solve_offsets(
    n: int,
    pairs: NDArray[np.int64],
    delays: NDArray[np.float64],
    weights: NDArray[np.float64],
    scales: NDArray[np.float64],
    *,
    iterations: int = 20,
) -> Solution:
    """Weighted least squares of offsets from pairwise delays, with Cauchy reweighting (IRLS).

    Minimises ``sum_p w_p rho((d_p - (o_b - o_a)) / s_p)`` with ``o_0 = 0``; the Cauchy weights
    ``1 / (1 + (r / s)^2)`` let consistent pairs outvote one bad pair (a loop of three is enough).

    Args:
        n: Number of recordings.
        pairs: (P, 2) indices (a, b).
        delays: (P,) ``local_a - local_b`` of the same event, seconds (= o_b - o_a).
        weights: (P,) prior weights (confidence / variance); 0 drops a pair.
        scales: (P,) residual scale of each pair in seconds (its expected precision).
        iterations: IRLS iterations.

    Returns:
        Solution.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    p = len(pairs)
    a = np.zeros((p, n))
    a[np.arange(p), pairs[:, 1]] = 1.0
    a[np.arange(p), pairs[:, 0]] -= 1.0
    a = a[:, 1:]  # offset 0 is fixed
    d = np.asarray(delays, dtype=np.float64)
    w0 = np.asarray(weights, dtype=np.float64)
    s = np.asarray(scales, dtype=np.float64)
    w = w0.copy()
    x = np.zeros(n - 1)
    for _ in range(iterations):
        sw = np.sqrt(w)
        x, *_ = np.linalg.lstsq(a * sw[:, None], d * sw, rcond=None)
        r = d - a @ x
        w_new = w0 / (1.0 + (r / s) ** 2)
        if np.allclose(w_new, w, rtol=1e-6, atol=1e-12):
            w = w_new
            break
        w = w_new
    offsets = np.concatenate([[0.0], x])
    return Solution(offsets=offsets, weights=w, residuals=d - a @ x)


def masked_ncc_multi(
    x: NDArray[np.floating],
    y: NDArray[np.floating],
    *,
    min_lag: int,
    max_lag: int,
    min_overlap: int,
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Masked normalised cross-correlation of every channel of ``x`` against every channel of ``y``, by FFT.

    One batched FFT per sum; each (lag, channel pair) is the Pearson correlation over that lag's
    overlap. A row with any NaN is missing (all channels of a video share its timestamps).

    Args:
        x: (N, A) signals of video a on a regular grid.
        y: (M, B) signals of video b, same spacing.
        min_lag: Smallest lag (samples).
        max_lag: Largest lag.
        min_overlap: Lags with fewer overlapping valid samples are invalid.

    Returns:
        (L,) lags, (L, A, B) correlations in [-1, 1], (L,) overlap in samples, (L,) validity;
        ``x[n] ~ y[n - lag]``.
    """
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    y = np.asarray(y, np.float64).reshape(len(y), -1)
    mx = np.all(np.isfinite(x), axis=1).astype(np.float64)
    my = np.all(np.isfinite(y), axis=1).astype(np.float64)
    # Standardise globally (conditioning of the sums), missing rows = 0.
    xv = np.where(mx[:, None] > 0, (x - np.nanmean(x, 0)) / (np.nanstd(x, 0) + 1e-12), 0.0)
    yv = np.where(my[:, None] > 0, (y - np.nanmean(y, 0)) / (np.nanstd(y, 0) + 1e-12), 0.0)
    nfft = sfft.next_fast_len(len(x) + len(y), real=True)
    lags = np.arange(min_lag, max_lag + 1)
    idx = lags % nfft

    def f(a: NDArray[np.float64]) -> NDArray[np.complex128]:
        return sfft.rfft(a, nfft, axis=0)

    def back(spec: NDArray[np.complex128]) -> NDArray[np.float64]:
        return sfft.irfft(spec, nfft, axis=0)[idx]

    fx, fy, fmx, fmy = f(xv), f(yv), f(mx), np.conj(f(my))
    n = np.round(back(fmx * fmy))
    sx = back(fx * fmy[:, None])  # (L, A)
    sxx = back(f(xv * xv) * fmy[:, None])
    sy = back(fmx[:, None] * np.conj(fy))  # (L, B)
    syy = back(fmx[:, None] * np.conj(f(yv * yv)))
    sxy = back(fx[:, :, None] * np.conj(fy)[:, None, :])  # (L, A, B)
    nn = np.maximum(n, 1.0)
    cov = sxy - sx[:, :, None] * sy[:, None, :] / nn[:, None, None]
    vx = np.maximum(sxx - sx * sx / nn[:, None], 0.0)
    vy = np.maximum(syy - sy * sy / nn[:, None], 0.0)
    den = np.sqrt(vx[:, :, None] * vy[:, None, :])
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = np.where(den > 1e-9 * nn[:, None, None], cov / den, 0.0)
    valid = n >= max(min_overlap, 3)
    return lags, np.clip(corr, -1.0, 1.0), n, valid


def aggregate_peak(
    corr: NDArray[np.float64],
    lags: NDArray[np.int64],
    overlap: NDArray[np.float64],
    valid: NDArray[np.bool_],
    *,
    top_k: int,
    lobe: int,
    samples_per_frame: float = 1.0,
) -> Peak:
    """Lag where the best channel pairs agree, weighed by the significance of their overlap.

    Per lag the ``top_k`` highest channel-pair correlations are averaged (views differ, so only
    some cells of a see what some cells of b see; which ones is unknown). The lag is chosen on
    the Fisher z-score ``atanh(r) * sqrt(n - 3)`` (n = overlap in frames), so that a short
    overlap, where any two smooth curves correlate, does not win over a long one; it is then
    refined by a parabola on the mean correlation within the main lobe.

    Args:
        corr: (L, A, B) correlations from :func:`masked_ncc_multi`.
        lags: (L,) lags in samples.
        overlap: (L,) overlap in samples.
        valid: (L,) usable lags.
        top_k: Channel pairs averaged per lag.
        lobe: Half width (samples) of the main lobe (refinement and sidelobe statistics).
        samples_per_frame: Grid samples per video frame (the z-score counts frames).

    Returns:
        Peak: ``lag``, ``value`` = mean top-k correlation, ``psr`` and ``second_ratio`` of the
        z-score (the best z over the best z outside the main lobe: ~1 when ambiguous).
    """
    cc = corr.reshape(len(lags), -1)
    k = max(1, min(top_k, cc.shape[1]))
    score = np.partition(cc, cc.shape[1] - k, axis=1)[:, -k:].mean(axis=1)
    n_frames = overlap / max(samples_per_frame, 1e-12)
    z = np.arctanh(np.clip(score, -0.999, 0.999)) * np.sqrt(np.maximum(n_frames - 3.0, 0.0))
    zp = _peak(z, lags, valid, lobe)
    if zp.value == 0.0 and zp.psr == 0.0:
        return zp
    i = int(np.argmin(np.abs(lags - round(zp.lag))))
    near = valid & (np.abs(lags - lags[i]) <= lobe)
    fine = _peak(score, lags, near, lobe)
    return Peak(lag=fine.lag, value=fine.value, psr=zp.psr, second_ratio=zp.second_ratio)


@dataclass(frozen=True, kw_only=True)
class LightEvent:
    """A sudden change of the scene's brightness (a light switched on or off, a flash)."""

    time_s: float  # local time of the switch, sub-frame (see :func:`light_events`)
    sign: int  # +1 brighter, -1 darker
    step: float  # size of the change, log brightness (0.4 = x1.5)


def light_events(
    times: NDArray[np.float64],
    thumbs: NDArray[np.floating],
    *,
    exposure_frames: float = 1.0,
    min_step: float = 0.1,
    noise_factor: float = 8.0,
) -> list[LightEvent]:
    """Sub-frame times of the light switches seen in a video.

    Model: frame k integrates the light over its exposure window ``[t_k - e/2, t_k + e/2]``
    (global shutter, ``e = exposure_frames`` x the median frame interval). A switch at ``t0``
    inside frame k's window leaves frame k partly in the new state: per pixel,
    ``f = (I_k - I_{k-1}) / (I_{k+1} - I_{k-1})`` is the fraction of the window after the switch,
    so ``t0 = t_k + e/2 - f e``. The switch frame is where the median over pixels of
    ``log I_{k+1} - log I_{k-1}`` (robust to a moving subject) is a local extremum beyond
    ``min_step`` and ``noise_factor`` x its robust spread over the clip; ``f`` is the median over
    the pixels that take part in the change (unsaturated, step over half the median step).
    When no frame is partly exposed (a shutter shorter than the frame interval, the switch in the
    gap between two exposures) the middle of the two frames is taken: error <= half the gap.

    Args:
        times: (F,) frame PTS, seconds, increasing.
        thumbs: (F, H, W) small grey frames (any scale, e.g. 0-255).
        exposure_frames: Exposure time as a fraction of the frame interval (phones indoors:
            close to 1).
        min_step: Smallest change counted, in log brightness (0.1: 10%).
        noise_factor: Times the robust spread of the per-frame change.

    Returns:
        Events in time order.
    """
    t = np.asarray(times, np.float64)
    n = len(t)
    if n < 3:
        return []
    x = np.asarray(thumbs, np.float64).reshape(n, -1)
    lx = np.log(x + 1.0)
    s = np.zeros(n)
    s[1:-1] = np.median(lx[2:] - lx[:-2], axis=1)
    spread = 1.4826 * float(np.median(np.abs(s[1:-1] - np.median(s[1:-1])))) + 1e-6
    thr = max(min_step, noise_factor * spread)
    a = np.abs(s)
    e = exposure_frames * float(np.median(np.diff(t)))  # the shutter does not follow VFR jitter
    saturated = 0.98 * float(x.max())
    events: list[LightEvent] = []
    for k in range(1, n - 1):
        if a[k] < thr or a[k] < a[k - 1] or a[k] <= a[k + 1]:
            continue
        before, cur, after = x[k - 1], x[k], x[k + 1]
        d = after - before
        ok = (np.maximum(before, after) < saturated) & (np.sign(d) == np.sign(s[k]))
        ok &= np.abs(lx[k + 1] - lx[k - 1]) > 0.5 * a[k]
        if ok.sum() < 4:
            continue
        f = float(np.clip(np.median((cur[ok] - before[ok]) / d[ok]), 0.0, 1.0))
        t0 = float(t[k] + e / 2 - f * e)
        # No partly exposed frame (a shutter shorter than the frame interval, the switch between
        # two exposures): the neighbour shows the same full step; take the middle of the gap.
        # The switch then lies between the end of one exposure and the start of the next.
        if exposure_frames < 0.9 and f < 0.05 and a[k + 1] > 0.7 * a[k]:
            t0 = float(0.5 * (t[k] + t[k + 1]))
        elif exposure_frames < 0.9 and f > 0.95 and a[k - 1] > 0.7 * a[k]:
            t0 = float(0.5 * (t[k - 1] + t[k]))
        events.append(LightEvent(time_s=t0, sign=int(np.sign(s[k])), step=float(a[k])))
    return events


def match_light_events(
    ev_a: list[LightEvent], ev_b: list[LightEvent], *, min_delay: float, max_delay: float, tolerance_s: float
) -> tuple[float, int] | None:
    """Delay ``local_a - local_b`` that lines up the most light events of the same sign.

    Every pair of same-sign events gives a candidate delay within ``[min_delay, max_delay]``;
    the candidate that the most event pairs agree with (within ``tolerance_s``; ties: the
    larger steps) wins, and the delay is the mean over its agreeing pairs.

    Returns:
        (delay in seconds, number of events matched), or None when no pair fits.
    """
    cands = [
        (ea.time_s - eb.time_s, ea.step + eb.step)
        for ea in ev_a
        for eb in ev_b
        if ea.sign == eb.sign and min_delay <= ea.time_s - eb.time_s <= max_delay
    ]
    if not cands:
        return None
    best = (0, 0.0, 0.0)
    for d, _ in cands:
        agree = [(c, w) for c, w in cands if abs(c - d) <= tolerance_s]
        key = (len(agree), sum(w for _, w in agree), float(np.mean([c for c, _ in agree])))
        if key[:2] > best[:2]:
            best = key
    return best[2], best[0]
