"""The relay's front end (docs/relay_agent.md section 2), in numpy, batched over ``B`` episodes.

Per channel a ring of the last ``N`` ADC codes indexed by the absolute sample number ``n mod N``
(floor modulo, so the pre-fill samples ``n = -N .. -1`` land in ring slots ``0 .. N-1``). Q14 integer
coefficients ``C[k] = rne(16384 cos(2 pi k/N))``, ``S[k] = rne(16384 sin(2 pi k/N))``. ``re``/``im``
are exact int64 sums of ``ring[k] * C[k]``/``S[k]``; ``mag = sqrt(double(re)*double(re) +
double(im)*double(im))`` (float64: mul, mul, add, sqrt); ``pu = float32(mag * k_ch)`` (one float64
multiply, then round to float32). ``FrontEnd`` keeps ``re``/``im`` with an exact integer sliding
update, which equals the full sum bit for bit. The C firmware is parity-tested bit for bit against it.
"""

from __future__ import annotations

import math

import numpy as np

N_CHANNELS = 6  # i_a, i_b, i_c, v_a, v_b, v_c
Q14 = 16384
ADC_MAX = 32767


def dft_coefficients(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Q14 DFT coefficients ``(C, S)`` as int64 arrays of length ``n`` (round half to even)."""
    if int(n) != n or n < 1:
        raise ValueError(f"samples_per_cycle must be a positive integer, got {n!r}")
    k = np.arange(int(n), dtype=np.float64)
    ang = 2.0 * math.pi * k / n
    c = np.round(Q14 * np.cos(ang)).astype(np.int64)
    s = np.round(Q14 * np.sin(ang)).astype(np.int64)
    return c, s


def k_channel(fs, nom, samples_per_cycle: int) -> np.ndarray:
    """Per-unit scale ``k_ch = 2 fs / (N * 16384 * 32767 * sqrt(2) * nom)`` (float64, left to right).

    ``fs`` is the channel's peak full scale, ``nom`` its RMS nominal. Channels with ``fs <= 0`` or
    ``nom <= 0`` are absent and get 0. The calibration stores the result in the tables; the firmware
    reads it rather than recomputing it.
    """
    fs = np.asarray(fs, dtype=np.float64)
    nom = np.asarray(nom, dtype=np.float64)
    present = (fs > 0) & (nom > 0)
    safe_nom = np.where(present, nom, 1.0)
    den = float(samples_per_cycle) * float(Q14) * float(ADC_MAX) * math.sqrt(2.0) * safe_nom
    return np.where(present, 2.0 * fs / den, 0.0)


def _check_k(k_ch) -> np.ndarray:
    k = np.asarray(k_ch, dtype=np.float64)
    if k.shape[-1:] != (N_CHANNELS,):
        raise ValueError(f"k_ch must have a last axis of {N_CHANNELS}, got shape {k.shape}")
    if not np.all(np.isfinite(k)) or np.any(k < 0):
        raise ValueError("k_ch must be finite and non-negative")
    return k


def _pu(re: np.ndarray, im: np.ndarray, k_ch: np.ndarray) -> np.ndarray:
    """float64 mul, mul, add, sqrt; float64 multiply by k_ch; round to float32."""
    rf = re.astype(np.float64)
    jf = im.astype(np.float64)
    mag = np.sqrt(rf * rf + jf * jf)
    return (mag * k_ch).astype(np.float32)


def magnitude_pu(ring, k_ch) -> np.ndarray:
    """Per-unit magnitudes of a ring of codes (pure function; the reference for ``FrontEnd``).

    ``ring``: (..., N, 6) integer codes, ``ring[..., n % N, ch] = code(n)``; ``k_ch``: (6,) or
    broadcastable (..., 6) float64. Returns (..., 6) float32.
    """
    r = np.asarray(ring)
    if r.ndim < 2 or r.shape[-1] != N_CHANNELS:
        raise ValueError(f"ring must have shape (..., N, {N_CHANNELS}), got {r.shape}")
    c, s = dft_coefficients(r.shape[-2])
    r64 = np.swapaxes(r.astype(np.int64), -1, -2)  # (..., 6, N)
    re = r64 @ c
    im = r64 @ s
    return _pu(re, im, _check_k(k_ch))


class FrontEnd:
    """One-cycle integer DFT for ``B`` episodes of one relay.

    ``FrontEnd(k_ch, samples_per_cycle)`` with ``k_ch`` (6,) or (B, 6) float64. ``prefill`` loads the
    pre-fault cycle; ``step(n, codes)`` stores ``code(n)`` at ``ring[n % N]`` and returns ``pu(n)``.
    ``re``/``im`` (B, 6) int64 are kept up to date by an exact sliding update.
    """

    def __init__(self, k_ch, samples_per_cycle: int = 16):
        self.k_ch = _check_k(k_ch)
        if self.k_ch.ndim not in (1, 2):
            raise ValueError(f"k_ch must be (6,) or (B, 6), got shape {self.k_ch.shape}")
        self.n = int(samples_per_cycle)
        self.c, self.s = dft_coefficients(self.n)
        self.ring: np.ndarray | None = None  # (B, N, 6) int64
        self.re: np.ndarray | None = None
        self.im: np.ndarray | None = None

    def prefill(self, codes, n0: int = 0) -> np.ndarray:
        """Fill the ring with ``codes`` (B, N, 6) int16, the samples ``n0-N .. n0-1`` in time order.

        Returns the pre-fault magnitudes (B, 6) float32 (to pre-fill the ``History``).
        """
        codes = np.asarray(codes)
        if codes.ndim != 3 or codes.shape[1:] != (self.n, N_CHANNELS):
            raise ValueError(f"prefill codes must be (B, {self.n}, {N_CHANNELS}), got {codes.shape}")
        if self.k_ch.ndim == 2 and self.k_ch.shape[0] != codes.shape[0]:
            raise ValueError(f"k_ch has {self.k_ch.shape[0]} rows but codes have B={codes.shape[0]}")
        slots = np.arange(n0 - self.n, n0) % self.n
        ring = np.empty(codes.shape, dtype=np.int64)
        ring[:, slots, :] = codes
        self.ring = ring
        r64 = np.swapaxes(ring, 1, 2)  # (B, 6, N) view
        self.re = r64 @ self.c
        self.im = r64 @ self.s
        return _pu(self.re, self.im, self.k_ch)

    def step(self, n: int, codes) -> np.ndarray:
        """Store ``codes`` (B, 6) as sample ``n`` and return the per-unit magnitudes (B, 6) float32."""
        if self.ring is None:
            raise RuntimeError("FrontEnd.step before prefill")
        codes = np.asarray(codes)
        if codes.shape != (self.ring.shape[0], N_CHANNELS):
            raise ValueError(f"codes must be ({self.ring.shape[0]}, {N_CHANNELS}), got {codes.shape}")
        k = n % self.n
        new = codes.astype(np.int64)
        delta = new - self.ring[:, k, :]
        self.ring[:, k, :] = new
        self.re += delta * self.c[k]
        self.im += delta * self.s[k]
        return _pu(self.re, self.im, self.k_ch)

    def magnitude(self) -> np.ndarray:
        """Current magnitudes recomputed from the ring with the full sums (for checks)."""
        return magnitude_pu(self.ring, self.k_ch)
