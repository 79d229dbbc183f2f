"""Causal low-pass filtering of the landmark streams (paper, "Data Filtering").

A Butterworth low-pass with a 10 Hz cutoff (paper: 4th order; 2nd while the posture prior is on,
``RefinementConfig.prior_filter_order``) is designed for the stream's real frame rate with
:func:`scipy.signal.butter` as second-order sections and run causally, one sample at a time, in transposed
direct form II (the recursion of :func:`scipy.signal.sosfilt`). For each section with coefficients
``(b0, b1, b2, 1, a1, a2)`` and state ``(z0, z1)``::

    y  = b0·x + z0
    z0 = b1·x − a1·y + z1
    z1 = b2·x − a2·y

At the first sample of a stream, and at the first sample after a gap, the state is set to the filter's steady
state for that sample (:func:`scipy.signal.sosfilt_zi` times the sample), so the output starts at the input
value instead of ringing up from zero.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy import signal

DEFAULT_CUTOFF_HZ = 10.0
DEFAULT_ORDER = 4


def design_lowpass(fps: float, cutoff_hz: float = DEFAULT_CUTOFF_HZ, order: int = DEFAULT_ORDER) -> np.ndarray:
    """Butterworth low-pass second-order sections for a stream sampled at ``fps``.

    Returns:
        ``(order // 2, 6)`` SOS coefficients as :func:`scipy.signal.butter` gives them.

    Raises:
        ValueError: if ``fps`` is not finite and positive or the cutoff is not below the Nyquist frequency.
    """
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps must be a positive finite number, got {fps!r}")
    if not 0 < cutoff_hz < fps / 2:
        raise ValueError(
            f"fps={fps:g} is too low for a {cutoff_hz:g} Hz low-pass cutoff: the frame rate must exceed "
            f"{2 * cutoff_hz:g} frames/s (twice the cutoff)"
        )
    return signal.butter(order, cutoff_hz, btype="low", fs=fps, output="sos")


@numba.njit(cache=True)
def sos_step(sos: np.ndarray, state: np.ndarray, x: np.ndarray, y: np.ndarray) -> None:
    """One sample of the recursion in the module docstring: ``sos`` (S, 6), ``state`` (S, 2, C) updated in place,
    ``x`` → ``y`` (C,)."""
    n_sections = sos.shape[0]
    for c in range(x.shape[0]):
        v = x[c]
        for s in range(n_sections):
            b0, b1, b2, a1, a2 = sos[s, 0], sos[s, 1], sos[s, 2], sos[s, 4], sos[s, 5]
            out = b0 * v + state[s, 0, c]
            state[s, 0, c] = b1 * v - a1 * out + state[s, 1, c]
            state[s, 1, c] = b2 * v - a2 * out
            v = out
        y[c] = v


@numba.njit(cache=True)
def sos_restart(zi: np.ndarray, state: np.ndarray, x: np.ndarray) -> None:
    """Set ``state`` (S, 2, C) to the steady state for the constant input ``x`` (C,): ``zi`` (S, 2) times the sample
    (the start of a stream and the first sample after a gap, see the module docstring)."""
    for s in range(state.shape[0]):
        for c in range(x.shape[0]):
            state[s, 0, c] = zi[s, 0] * x[c]
            state[s, 1, c] = zi[s, 1] * x[c]


class StreamingLowpass:
    """Causal Butterworth low-pass over a vector of channels, one sample per :meth:`step`.

    Args:
        fps: sampling rate of the stream (frames/s).
        n_channels: number of independent channels filtered in parallel.
        cutoff_hz, order: the filter design (paper: 10 Hz, 4th order).
    """

    def __init__(self, fps: float, n_channels: int, cutoff_hz: float = DEFAULT_CUTOFF_HZ, order: int = DEFAULT_ORDER):
        self.sos = np.ascontiguousarray(design_lowpass(fps, cutoff_hz, order))
        self.zi = np.ascontiguousarray(signal.sosfilt_zi(self.sos))
        """(S, 2) steady state of each section for a unit input."""
        self.n_channels = int(n_channels)
        self.state = np.zeros((self.sos.shape[0], 2, self.n_channels))
        """(S, 2, n_channels) the sections' delay values (updated in place)."""
        self._started = False

    def reset(self) -> None:
        """Forget the stream; the next sample restarts the filter at steady state (used after a gap)."""
        self._started = False

    def step(self, x: np.ndarray) -> np.ndarray:
        """Filter one sample.

        Args:
            x: ``(n_channels,)`` finite values.

        Returns:
            ``(n_channels,)`` filtered values (a new array).
        """
        x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1)
        if x.shape[0] != self.n_channels:
            raise ValueError(f"expected {self.n_channels} channels, got {x.shape[0]}")
        if not self._started:
            sos_restart(self.zi, self.state, x)
            self._started = True
        y = np.empty_like(x)
        sos_step(self.sos, self.state, x, y)
        return y
