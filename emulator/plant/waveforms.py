"""Waveform synthesis at the relay sample rate from per-state phasors (docs/relay_agent.md section 1).

Conventions:
- A phasor ``P`` (complex, RMS) gives ``x(t) = sqrt(2) * Re(P * exp(j 2 pi f t))``; sample ``n`` is at
  ``t = n / (N f)``, so ``x[n] = sqrt(2) * (Re P * cos(2 pi k / N) - Im P * sin(2 pi k / N))`` with
  ``k = n mod N`` (the angle is reduced exactly, so long episodes lose no precision).
- Network states are piecewise constant: a state holds from its start sample until the next one.
- DC offset (``dc_offset``): at fault inception sample ``n_f`` each *current* channel gets
  ``dc0 * exp(-(n - n_f) / (dc_tau_cycles * N))`` for ``n >= n_f`` with
  ``dc0 = x_pre(n_f) - x_fault(n_f)``, so the instantaneous current is continuous at inception
  (an inductive circuit's current cannot jump). Voltage channels get none.
- Noise: white Gaussian, standard deviation ``noise_pu * full_scale`` per channel, drawn from the
  generator passed in, in sample-major order (``(n_samples, B, C)``), so ``StepSynth`` stepping
  sample by sample draws exactly the same numbers as ``sample_states`` does in one call. Or, with an
  ``EpisodeNoise`` in place of the generator, from one stream per episode seeded by (seed, episode
  id), so an episode's waveform does not depend on the batch it runs in (the evaluation and the
  emulator draw the same samples whether they run one episode or a thousand).
- ADC: ``code = clamp(round_half_even(x / fs * 32767), -32768, 32767)`` (``adc_codes``).

``sample_states`` and ``StepSynth`` compute every sample with the same operations in the same
order, so on the same state sequence and generator state they give bit-identical samples.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .types import PlantError

__all__ = ["DcOffset", "EpisodeNoise", "RecordedNoise", "StepSynth", "WaveformConfig", "adc_codes",
           "current_full_scale", "sine_samples", "voltage_full_scale"]

SQRT2 = math.sqrt(2.0)


# ---------------------------------------------------------------------------------------- config

@dataclass(frozen=True)
class WaveformConfig:
    """The ``[waveform]`` table, plus ``samples_per_cycle`` and ``frequency_hz`` from ``[sampling]``."""

    dc_offset: bool = True
    dc_tau_cycles: float = 1.5
    noise_pu: float = 0.002
    adc_bits: int = 16
    adc_headroom: float = 1.25
    v_fs_pu: float = 1.5
    samples_per_cycle: int = 16
    frequency_hz: float = 60.0

    @classmethod
    def from_dict(cls, d: Mapping, sampling: Mapping | None = None) -> WaveformConfig:
        """From the ``[waveform]`` table and (optionally) the ``[sampling]`` table. Missing keys take
        the paper defaults; unknown keys or bad values raise PlantError naming the key."""
        if not isinstance(d, Mapping):
            raise PlantError(f"waveform: expected a table, got {d!r}")
        own = ("dc_offset", "dc_tau_cycles", "noise_pu", "adc_bits", "adc_headroom", "v_fs_pu")
        unknown = sorted(set(d) - set(own))
        if unknown:
            raise PlantError(f"waveform: unknown key {unknown[0]!r}")
        kw = {k: d[k] for k in own if k in d}
        if sampling is not None:
            for k in ("samples_per_cycle", "frequency_hz"):
                if k in sampling:
                    kw[k] = sampling[k]
        cfg = cls(**kw)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        def num(key, v, where="waveform"):
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise PlantError(f"{where}.{key}: expected a number, got {v!r}")
            return float(v)

        if not isinstance(self.dc_offset, bool):
            raise PlantError(f"waveform.dc_offset: expected true or false, got {self.dc_offset!r}")
        if num("dc_tau_cycles", self.dc_tau_cycles) <= 0:
            raise PlantError(f"waveform.dc_tau_cycles: must be > 0, got {self.dc_tau_cycles!r}")
        if num("noise_pu", self.noise_pu) < 0:
            raise PlantError(f"waveform.noise_pu: must be >= 0, got {self.noise_pu!r}")
        if isinstance(self.adc_bits, bool) or not isinstance(self.adc_bits, int):
            raise PlantError(f"waveform.adc_bits: expected an integer, got {self.adc_bits!r}")
        if not 2 <= self.adc_bits <= 16:
            raise PlantError(f"waveform.adc_bits: must be in 2..16 (int16 codes), got {self.adc_bits!r}")
        if num("adc_headroom", self.adc_headroom) < 1.0:
            raise PlantError(f"waveform.adc_headroom: must be >= 1, got {self.adc_headroom!r}")
        if num("v_fs_pu", self.v_fs_pu) <= 0:
            raise PlantError(f"waveform.v_fs_pu: must be > 0, got {self.v_fs_pu!r}")
        spc = self.samples_per_cycle
        if isinstance(spc, bool) or not isinstance(spc, int) or spc < 4:
            raise PlantError(f"sampling.samples_per_cycle: expected an integer >= 4, got {spc!r}")
        if num("frequency_hz", self.frequency_hz, "sampling") <= 0:
            raise PlantError(f"sampling.frequency_hz: must be > 0, got {self.frequency_hz!r}")

    @property
    def tau_samples(self) -> float:
        return self.dc_tau_cycles * self.samples_per_cycle


def current_full_scale(cfg: WaveformConfig, i_max_a):
    """Current channel full scale (peak, A): adc_headroom * sqrt(2) * largest fault current (RMS)."""
    return cfg.adc_headroom * SQRT2 * np.asarray(i_max_a, dtype=float)


def voltage_full_scale(cfg: WaveformConfig, v_nom_v):
    """Voltage channel full scale (peak, V): v_fs_pu * sqrt(2) * nominal phase-to-neutral (RMS)."""
    return cfg.v_fs_pu * SQRT2 * np.asarray(v_nom_v, dtype=float)


# ---------------------------------------------------------------------------------------- ADC

def adc_codes(x, full_scale, bits: int = 16) -> np.ndarray:
    """Signed ADC codes: ``clamp(round_half_even(x / fs * qmax), -qmax - 1, qmax)``, ``qmax =
    2**(bits-1) - 1`` (32767 for the contract's 16 bits), float64 in that order, as int16.

    ``full_scale`` (peak) broadcasts against ``x`` (e.g. shape (C,) for channels last); channels
    with full scale 0 are absent and give code 0. Non-finite samples are an error."""
    x = np.asarray(x, dtype=np.float64)
    fs = np.asarray(full_scale, dtype=np.float64)
    if not np.all(np.isfinite(x)):
        raise PlantError("ADC input has non-finite samples")
    if np.any(fs < 0) or not np.all(np.isfinite(fs)):
        raise PlantError("ADC full scale must be finite and >= 0")
    if not 2 <= bits <= 16:
        raise PlantError(f"ADC bits must be in 2..16, got {bits}")
    qmax = float(2 ** (bits - 1) - 1)
    present = fs > 0
    safe = np.where(present, fs, 1.0)
    code = np.rint(x / safe * qmax)
    code = np.clip(code, -qmax - 1.0, qmax)
    code = np.where(present, code, 0.0)
    return code.astype(np.int16)


# ---------------------------------------------------------------------------------------- synthesis

def _tables(n_per_cycle: int) -> tuple[np.ndarray, np.ndarray]:
    k = np.arange(n_per_cycle)
    ang = 2.0 * np.pi * k / n_per_cycle
    return np.cos(ang), np.sin(ang)


def sine_samples(phasors, n, samples_per_cycle: int = 16) -> np.ndarray:
    """Instantaneous values of RMS phasors at integer sample numbers ``n``.

    ``phasors`` (..., C) complex and ``n`` (scalar or array) broadcast as ``phasors[..., None, :]``
    against ``n[:, None]`` when ``n`` is an array: the result is (..., len(n), C); for a scalar ``n``
    it is (..., C)."""
    cos, sin = _tables(samples_per_cycle)
    p = np.asarray(phasors, dtype=np.complex128)
    n = np.asarray(n)
    k = np.mod(n, samples_per_cycle)
    if n.ndim == 0:
        return SQRT2 * (p.real * cos[k] - p.imag * sin[k])
    return SQRT2 * (p.real[..., None, :] * cos[k][:, None] - p.imag[..., None, :] * sin[k][:, None])


def _wave_at(p: np.ndarray, k, cos, sin):
    """(B, C) phasors at per-episode residues k (B,) -> (B, C)."""
    return SQRT2 * (p.real * cos[k][:, None] - p.imag * sin[k][:, None])


@dataclass(frozen=True)
class DcOffset:
    """Where DC offset goes: per-episode inception sample (``-1``: none) and the current channels."""

    inception: object          # int or (B,) int array
    current: object            # (C,) bool: True for current channels


def _noise_scale(cfg: WaveformConfig, full_scale, rng, shape) -> np.ndarray | None:
    if cfg.noise_pu == 0:
        return None
    if rng is None or full_scale is None:
        raise PlantError("waveform noise (noise_pu > 0) needs a random generator and channel full scales")
    return np.broadcast_to(cfg.noise_pu * np.asarray(full_scale, dtype=np.float64), shape)


def sample_states(phasors_by_state: Sequence[tuple[object, np.ndarray]], n_samples: int,
                  cfg: WaveformConfig, rng: np.random.Generator | None = None,
                  dc: DcOffset | None = None, full_scale=None, first_sample: int = 0) -> np.ndarray:
    """Samples ``n = first_sample .. first_sample + n_samples - 1`` of a fixed state sequence.

    ``phasors_by_state``: ``[(start, phasors (B, C) complex), ...]``; ``start`` is an int or a (B,)
    int array (per episode), non-decreasing along the list. State k holds for ``n >= start_k`` until
    the next state starts; the first state also holds before its start. ``dc``: DC offset at each
    episode's inception sample (which must be a state start there). ``full_scale`` (C,) or (B, C):
    peak full scale per channel, needed for noise. Returns float64 (B, n_samples, C)."""
    if not phasors_by_state:
        raise PlantError("no network states given")
    states = [np.asarray(p, dtype=np.complex128) for _, p in phasors_by_state]
    B, C = states[0].shape
    for p in states:
        if p.shape != (B, C):
            raise PlantError(f"state phasors must all be (B, C) = {(B, C)}, got {p.shape}")
    starts = [np.broadcast_to(np.asarray(s, dtype=np.int64), (B,)) for s, _ in phasors_by_state]
    for a, b in zip(starts[1:-1], starts[2:], strict=True):
        if np.any(b < a):
            raise PlantError("state start samples must be non-decreasing")
    N = cfg.samples_per_cycle
    cos, sin = _tables(N)
    n = first_sample + np.arange(n_samples, dtype=np.int64)
    k = np.mod(n, N)
    which = np.zeros((B, n_samples), dtype=np.int64)
    for i in range(1, len(states)):
        which[n[None, :] >= starts[i][:, None]] = i
    x = np.empty((B, n_samples, C))
    for i, p in enumerate(states):
        w = SQRT2 * (p.real[:, None, :] * cos[k][None, :, None] - p.imag[:, None, :] * sin[k][None, :, None])
        sel = which == i
        x[sel] = w[sel]

    if dc is not None and cfg.dc_offset:
        inc = np.broadcast_to(np.asarray(dc.inception, dtype=np.int64), (B,))
        cur = np.broadcast_to(np.asarray(dc.current, dtype=bool), (C,))
        on = inc >= 0
        if np.any(on):
            # the state just before and at inception, per episode
            idx_pre = np.zeros(B, dtype=np.int64)
            idx_f = np.zeros(B, dtype=np.int64)
            for i in range(1, len(states)):
                idx_pre[starts[i] <= inc - 1] = i
                idx_f[starts[i] <= inc] = i
            kf = np.mod(inc, N)
            stack = np.stack(states)                    # (S, B, C)
            ar = np.arange(B)
            pre = _wave_at(stack[idx_pre, ar], kf, cos, sin)
            fault = _wave_at(stack[idx_f, ar], kf, cos, sin)
            dc0 = np.where(cur[None, :] & on[:, None], pre - fault, 0.0)
            age = n[None, :] - inc[:, None]              # (B, n_samples)
            active = (age >= 0) & on[:, None]
            decay = np.where(active, np.exp(-np.where(active, age, 0) / cfg.tau_samples), 0.0)
            x = x + dc0[:, None, :] * decay[:, :, None]

    scale = _noise_scale(cfg, full_scale, rng, (B, C))
    if scale is not None:
        noise = rng.standard_normal((n_samples, B, C)).transpose(1, 0, 2)
        x = x + noise * scale[:, None, :]
    return x


class EpisodeNoise:
    """Standard normal noise with one stream per episode: episode ``b`` draws from its own PCG64
    generator seeded by ``SeedSequence([seed, ids[b]])``, ``channels`` numbers per sample, in sample
    order from ``first_sample`` on. ``block(n0, n1)`` gives samples ``n0 .. n1 - 1`` of every episode,
    (K, B, C); a stream's numbers do not depend on how it is cut into blocks (numpy's generators draw
    sequentially), so stepping sample by sample and in blocks give the same noise. Access moves
    forward: samples before the last block's start are forgotten."""

    def __init__(self, seed: int, ids, channels: int, first_sample: int = 0, chunk: int = 64):
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if int(channels) < 1 or int(chunk) < 1:
            raise PlantError(f"EpisodeNoise: channels and chunk must be >= 1, got {channels}, {chunk}")
        self.seed, self.ids, self.channels, self.chunk = int(seed), ids, int(channels), int(chunk)
        self._gens = [np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, int(i)])))
                      for i in ids]
        self._start = int(first_sample)                          # sample number of _buf[:, 0]
        self._buf = np.empty((len(ids), 0, self.channels))

    def __len__(self) -> int:
        return len(self.ids)

    def block(self, n0: int, n1: int) -> np.ndarray:
        """Samples ``n0 .. n1 - 1`` of every episode: float64 (n1 - n0, B, C)."""
        n0, n1 = int(n0), int(n1)
        if n0 < self._start or n1 < n0:
            raise PlantError(f"EpisodeNoise: samples {n0}..{n1 - 1} requested, stream is at {self._start}")
        drop = n0 - self._start
        if drop:
            self._buf, self._start = self._buf[:, drop:], n0
        short = n1 - self._start - self._buf.shape[1]
        if short > 0:
            k = self.chunk * -(-short // self.chunk)
            new = np.stack([g.standard_normal((k, self.channels)) for g in self._gens]) if len(self._gens) \
                else np.empty((0, k, self.channels))
            self._buf = np.concatenate([self._buf, new], axis=1)
        return self._buf[:, : n1 - n0].transpose(1, 0, 2)


class RecordedNoise(EpisodeNoise):
    """An ``EpisodeNoise``'s numbers drawn once and replayed: ``samples`` (K, B, C) are samples
    ``first_sample .. first_sample + K - 1`` of B streams (an ``EpisodeNoise.block``, columns in any
    order or repeated); ``block`` gives them as the streams would, and samples past the recording are
    an error. Runs of the same episodes (a validation repeated on the same draw) share one recording
    instead of drawing their streams again."""

    def __init__(self, samples: np.ndarray, first_sample: int = 0):
        x = np.asarray(samples, dtype=np.float64)
        if x.ndim != 3:
            raise PlantError(f"RecordedNoise: samples must be (K, B, C), got shape {x.shape}")
        self.seed, self.ids, self.channels, self.chunk = -1, np.arange(x.shape[1]), x.shape[2], 1
        self._gens = []
        self._start = int(first_sample)
        self._buf = x.transpose(1, 0, 2)

    def block(self, n0: int, n1: int) -> np.ndarray:
        end = self._start + self._buf.shape[1]
        if int(n1) > end:
            raise PlantError(f"RecordedNoise: samples up to {int(n1) - 1} requested, the recording ends at {end - 1}")
        return super().block(n0, n1)


def _noise_block(rng, n0: int, n1: int, shape: tuple[int, int]) -> np.ndarray:
    """(n1 - n0, B, C) standard normals from a generator (sample-major) or an ``EpisodeNoise``."""
    if isinstance(rng, EpisodeNoise):
        if (len(rng), rng.channels) != tuple(shape):
            raise PlantError(f"EpisodeNoise of {len(rng)} episodes x {rng.channels} channels, synthesis has {shape}")
        return rng.block(n0, n1)
    return rng.standard_normal((n1 - n0, *shape))


class StepSynth:
    """Incremental synthesis for an environment that steps all episodes sample by sample while each
    episode's network state changes at its own steps.

    State: current phasors (B, C), DC amplitude (B, C) and decay start (B,) per episode.
    Call ``set_state`` for the episodes whose state changes at sample ``n`` (before ``sample(n)``),
    then ``sample(n)``; or ``block(n0, n1)`` for samples over which no state changes. Same arithmetic
    (and noise order) as ``sample_states``; ``rng``: a generator or an ``EpisodeNoise``; ``noise_mult``
    (B,): each episode's noise standard deviation times its factor (None: ``noise_pu`` for all)."""

    def __init__(self, cfg: WaveformConfig, phasors, current=None, full_scale=None,
                 rng: np.random.Generator | None = None, noise_mult=None):
        cfg.validate()
        self.cfg = cfg
        self.phasors = np.array(phasors, dtype=np.complex128)
        if self.phasors.ndim != 2:
            raise PlantError(f"phasors must be (B, C), got shape {self.phasors.shape}")
        B, C = self.phasors.shape
        self.current = (np.zeros(C, dtype=bool) if current is None
                        else np.broadcast_to(np.asarray(current, dtype=bool), (C,)).copy())
        self.full_scale = None if full_scale is None else np.broadcast_to(
            np.asarray(full_scale, dtype=np.float64), (B, C)).copy()
        self.rng = rng
        self._scale = _noise_scale(cfg, self.full_scale, rng, (B, C))
        if noise_mult is not None and self._scale is not None:   # each episode's noise x its own factor
            mult = np.asarray(noise_mult, dtype=np.float64)
            if mult.shape != (B,) or not (mult >= 0).all():
                raise PlantError(f"noise_mult must be ({B},) factors >= 0, got shape {mult.shape}")
            self._scale = self._scale * mult[:, None]
        self.dc_amp = np.zeros((B, C))
        self.dc_start = np.full(B, -1, dtype=np.int64)
        self._cos, self._sin = _tables(cfg.samples_per_cycle)

    @property
    def shape(self) -> tuple[int, int]:
        return self.phasors.shape

    def set_state(self, mask, phasors, n, inception: bool = False, clear_dc=None) -> None:
        """New phasors for the episodes in ``mask`` (B,) bool, effective from sample ``n`` on.

        ``phasors``: (B, C) (rows outside ``mask`` ignored) or (mask.sum(), C). ``inception``: a
        fault starts at ``n``: the DC offset of those episodes becomes ``x_old(n) - x_new(n)`` on the
        current channels, decaying from ``n`` (when ``dc_offset`` is on). ``clear_dc``: True, or a
        (C,) / (B, C) bool array of channels whose DC offset stops (e.g. when the fault is cleared)."""
        B, C = self.phasors.shape
        mask = np.broadcast_to(np.asarray(mask, dtype=bool), (B,))
        p = np.asarray(phasors, dtype=np.complex128)
        m = int(mask.sum())
        if p.shape == (B, C):
            new = p[mask]
        elif p.shape == (m, C):
            new = p
        else:
            raise PlantError(f"phasors must be (B, C) or (selected, C), got {p.shape}")
        if m == 0:
            return
        n = int(n)
        if inception and self.cfg.dc_offset:
            k = np.full(m, n % self.cfg.samples_per_cycle)
            old = _wave_at(self.phasors[mask], k, self._cos, self._sin)
            fault = _wave_at(new, k, self._cos, self._sin)
            self.dc_amp[mask] = np.where(self.current[None, :], old - fault, 0.0)
            self.dc_start[mask] = n
        if clear_dc is not None and clear_dc is not False:
            ch = np.ones((B, C), dtype=bool) if clear_dc is True else np.broadcast_to(
                np.asarray(clear_dc, dtype=bool), (B, C))
            self.dc_amp[mask[:, None] & ch] = 0.0
        self.phasors[mask] = new

    def sample(self, n: int) -> np.ndarray:
        """Sample ``n`` of every episode: float64 (B, C)."""
        return self.block(n, n + 1)[0]

    def block(self, n0: int, n1: int) -> np.ndarray:
        """Samples ``n0 .. n1 - 1`` of every episode in the current states: float64 (K, B, C), each
        element computed as ``sample`` computes it (the same operations in the same order)."""
        n0, n1 = int(n0), int(n1)
        B, C = self.phasors.shape
        k = np.mod(np.arange(n0, n1), self.cfg.samples_per_cycle)
        p = self.phasors[None]
        x = SQRT2 * (p.real * self._cos[k][:, None, None] - p.imag * self._sin[k][:, None, None])
        if self.cfg.dc_offset:
            age = np.arange(n0, n1)[:, None] - self.dc_start[None, :]
            active = (self.dc_start[None, :] >= 0) & (age >= 0)
            if np.any(active):
                decay = np.where(active, np.exp(-np.where(active, age, 0) / self.cfg.tau_samples), 0.0)
                x = x + self.dc_amp[None] * decay[:, :, None]
        if self._scale is not None:
            x = x + _noise_block(self.rng, n0, n1, (B, C)) * self._scale[None]
        return x
