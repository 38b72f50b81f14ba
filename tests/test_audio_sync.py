"""Audio sync on long tracks: the correlation's memory is bounded, the offset stays sub-sample exact (issue 19)."""

from __future__ import annotations

import tracemalloc

import numpy as np
from numpy.typing import NDArray
from scipy import fft as sfft

from sfm_face.capture.signals import gcc_phat_two_stage

RATE = 48000


def _clap_tracks(seconds: float, delay: float, seed: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Two tracks of room noise (-50 dBFS) with one clap, b's ``delay`` samples (fractional) before a's."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    t = np.arange(4096) / RATE
    clap = 0.5 * (1.0 - np.exp(-t / 0.0002)) * np.exp(-t / 0.010) * rng.standard_normal(4096)
    spec = sfft.rfft(clap, 8192)
    frac = delay - np.floor(delay)
    late = sfft.irfft(spec * np.exp(-2j * np.pi * sfft.rfftfreq(8192) * frac), 8192)  # band-limited sub-sample shift
    x = (0.003 * rng.standard_normal(n)).astype(np.float32)
    y = (0.003 * rng.standard_normal(n)).astype(np.float32)
    at = int(0.6 * n)
    y[at : at + 8192] += np.pad(clap, (0, 4096)).astype(np.float32)
    x[at + int(np.floor(delay)) : at + int(np.floor(delay)) + 8192] += late.astype(np.float32)
    return x, y


def test_long_track_correlation_memory_is_bounded_and_offset_subsample() -> None:
    seconds, delay = 30.0, 7345.37  # a 30 s capture, phones started 153 ms apart
    gcc_phat_two_stage(*_clap_tracks(2.0, 10.0, 1), min_lag=-RATE, max_lag=RATE, band=(200.0, 8000.0), rate=RATE)  # warm-up
    x, y = _clap_tracks(seconds, delay, 0)
    window = dict(min_lag=-len(y) + RATE // 2, max_lag=len(x) - RATE // 2, band=(200.0, 8000.0), rate=RATE)
    tracemalloc.start()
    pk = gcc_phat_two_stage(x, y, **window)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    # One spectrum of a whole-track float64 GCC-PHAT (rfft of 2 x 30 s at 48 kHz, complex128) is 23 MB alone, and
    # the whole transform took ~234 MB at 30 s (scripts/bench_audio_sync.py, 6 pairs); measured here: 3.6 MB.
    whole_spectrum = 16 * (sfft.next_fast_len(len(x) + len(y), real=True) // 2 + 1)
    bound = 6e6
    assert bound < whole_spectrum / 3
    assert peak < bound, f"{peak / 1e6:.1f} MB"
    # measured: |error| 0.0065 samples (0.14 us); 0.1 ms = 4.8 samples is the bound
    assert abs(pk.lag - delay) / RATE < 1e-4, pk
    assert abs(pk.lag - delay) < 0.1, pk
    assert pk.psr > 12.0 and pk.second_ratio > 1.5, pk  # confident (SyncConfig.audio_min_psr = 12); measured PSR 1150, second_ratio 14
    # noise alone stays below the confidence threshold (measured PSR ~5, sqrt(2 ln L) of L lags)
    rng = np.random.default_rng(5)
    noise = [(0.003 * rng.standard_normal(len(x))).astype(np.float32) for _ in range(2)]
    assert gcc_phat_two_stage(noise[0], noise[1], **window).psr < 8.0
