"""Waveform synthesis: sine samples, ADC rounding, DC offset continuity, noise, StepSynth parity."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from emulator.plant.types import PlantError
from emulator.plant.waveforms import (
    DcOffset,
    StepSynth,
    WaveformConfig,
    adc_codes,
    current_full_scale,
    sample_states,
    sine_samples,
    voltage_full_scale,
)

ROOT = Path(__file__).resolve().parent.parent
CLEAN = WaveformConfig(dc_offset=False, noise_pu=0.0)


def test_config_from_paper_and_quick():
    from nestrelay.config import load_config

    for name in ("paper", "product", "quick"):
        d = load_config(ROOT / "configs" / f"{name}.toml").data
        cfg = WaveformConfig.from_dict(d["waveform"], d["sampling"])
        assert cfg == WaveformConfig()
    assert WaveformConfig().tau_samples == 24.0


@pytest.mark.parametrize("d, msg", [
    ({"dc_tau_cycles": 0}, "waveform.dc_tau_cycles"),
    ({"noise_pu": -0.1}, "waveform.noise_pu"),
    ({"adc_bits": 24}, "waveform.adc_bits"),
    ({"adc_bits": 16.0}, "waveform.adc_bits"),
    ({"adc_headroom": 0.5}, "waveform.adc_headroom"),
    ({"v_fs_pu": "1.5"}, "waveform.v_fs_pu"),
    ({"dc_offset": 1}, "waveform.dc_offset"),
    ({"colour": 1}, "unknown key 'colour'"),
])
def test_config_errors(d, msg):
    with pytest.raises(PlantError, match=msg):
        WaveformConfig.from_dict(d)


def test_config_sampling_errors():
    with pytest.raises(PlantError, match="sampling.samples_per_cycle"):
        WaveformConfig.from_dict({}, {"samples_per_cycle": 2})


def test_pure_sine_samples_and_rms():
    N = 16
    P = np.array([[100.0 * np.exp(1j * 0.3), 7200.0 * np.exp(-2j)]])
    x = sample_states([(0, P)], 5 * N, CLEAN)
    n = np.arange(5 * N)
    want = math.sqrt(2) * np.abs(P[0])[None, :] * np.cos(2 * np.pi * n[:, None] / N + np.angle(P[0])[None, :])
    np.testing.assert_allclose(x[0], want, rtol=0, atol=1e-9 * 7200)
    rms = np.sqrt(np.mean(x[0, :N] ** 2, axis=0))
    np.testing.assert_allclose(rms, np.abs(P[0]), rtol=1e-12)
    # sample n at t = n / (N f): a real phasor peaks at n = 0, 16, ...
    assert x[0, 0, 0] == pytest.approx(math.sqrt(2) * 100 * math.cos(0.3))
    # angle reduction mod N: a far-away sample equals its residue's
    far = sine_samples(P, np.array([3, 3 + 16 * 10**6]), N)
    assert np.array_equal(far[0, 0], far[0, 1])
    np.testing.assert_allclose(sine_samples(P[0], 5, N), x[0, 5], rtol=1e-15)
    # first_sample shifts time
    x2 = sample_states([(0, P)], 4, CLEAN, first_sample=-N)
    np.testing.assert_array_equal(x2[0], x[0, :4])


def test_adc_rounding_clipping_half_even():
    fs = 32767.0                                  # 1 unit per code
    x = np.array([0.5, 1.5, 2.5, -0.5, -1.5, 2.4999, 2.5001, 32766.6, 40000.0, -32768.4, -50000.0])
    assert np.all((x[:5] / fs * 32767) == x[:5])      # exact halves: the test checks half-even
    got = adc_codes(x, fs)
    assert got.dtype == np.int16
    assert got.tolist() == [0, 2, 2, 0, -2, 2, 3, 32767, 32767, -32768, -32768]
    # float64, divide then multiply: matches the formula exactly
    rng = np.random.default_rng(0)
    y = rng.normal(0, 300, 1000)
    ref = np.clip(np.rint(y / 437.5 * 32767), -32768, 32767)
    assert np.array_equal(adc_codes(y, 437.5), ref.astype(np.int16))
    # per-channel full scale broadcast; absent channel (fs 0) gives 0
    z = adc_codes(np.array([[1.0, 1.0, 5.0]]), np.array([2.0, 1.0, 0.0]))
    assert z.tolist() == [[16384, 32767, 0]]
    assert adc_codes(np.array([0.75]), 1.0, bits=3).tolist() == [2]     # 0.75 * 3 = 2.25 -> 2
    assert adc_codes(np.array([1.0, 3.0, -1.0, -3.0]), 2.0, bits=2).tolist() == [0, 1, 0, -2]
    with pytest.raises(PlantError, match="non-finite"):
        adc_codes(np.array([np.nan]), 1.0)


def test_full_scales():
    cfg = WaveformConfig()
    assert current_full_scale(cfg, 1000.0) == pytest.approx(1.25 * math.sqrt(2) * 1000)
    assert voltage_full_scale(cfg, 14376.0) == pytest.approx(1.5 * math.sqrt(2) * 14376)


def _fault_case(B=3, C=6):
    rng = np.random.default_rng(3)
    P0 = (rng.normal(size=(B, C)) + 1j * rng.normal(size=(B, C))) * 50
    P1 = P0 * 8 * np.exp(-1.1j)
    P2 = P0 * 0.1
    f = np.array([20, 37, -1])[:B]          # episode 2: no fault (state unchanged at 10**6)
    o = np.array([30, 60, -1])[:B]
    f_start = np.where(f >= 0, f, 10**6)
    o_start = np.where(o >= 0, o, 10**6)
    current = np.array([True] * 3 + [False] * 3)[:C]
    return P0, P1, P2, f, o, f_start, o_start, current


def test_dc_offset_continuity_at_inception():
    cfg = dataclasses.replace(WaveformConfig(), noise_pu=0.0)
    P0, P1, P2, f, o, f_start, o_start, cur = _fault_case()
    x = sample_states([(0, P0), (f_start, P1), (o_start, P2)], 80, cfg, dc=DcOffset(f, cur))
    x_nodc = sample_states([(0, P0), (f_start, P1), (o_start, P2)], 80, CLEAN)
    for b in range(2):
        nf = f[b]
        pre_at_nf = sine_samples(P0[b], nf)
        # currents: the sample at inception equals the pre-fault waveform (no step)
        np.testing.assert_allclose(x[b, nf, :3], pre_at_nf[:3], rtol=1e-12, atol=1e-9)
        # voltages step to the fault state
        np.testing.assert_allclose(x[b, nf, 3:], sine_samples(P1[b], nf)[3:], rtol=1e-12)
        # decays with tau = 1.5 cycles = 24 samples
        dc0 = pre_at_nf[:3] - sine_samples(P1[b], nf)[:3]
        d = x[b, nf + 5, :3] - x_nodc[b, nf + 5, :3]
        np.testing.assert_allclose(d, dc0 * math.exp(-5 / 24), rtol=1e-9)
        assert np.array_equal(x[b, :nf], x_nodc[b, :nf])
    assert np.array_equal(x[2], x_nodc[2])      # no fault: no offset
    # dc_offset off: none
    off = sample_states([(0, P0), (f_start, P1)], 80, CLEAN, dc=DcOffset(f, cur))
    assert np.array_equal(off, sample_states([(0, P0), (f_start, P1)], 80, CLEAN))


def test_noise_std():
    cfg = dataclasses.replace(WaveformConfig(), dc_offset=False, noise_pu=0.01)
    P = np.zeros((4, 2), dtype=complex)
    fs = np.array([1000.0, 30000.0])
    x = sample_states([(0, P)], 5000, cfg, rng=np.random.default_rng(9), full_scale=fs)
    std = x.reshape(-1, 2).std(axis=0)
    np.testing.assert_allclose(std, 0.01 * fs, rtol=0.02)
    assert abs(x[..., 0].mean()) < 0.05 * 10
    with pytest.raises(PlantError, match="needs a random generator"):
        sample_states([(0, P)], 10, cfg)


@pytest.mark.parametrize("noise", [0.0, 0.003])
def test_stepsynth_equals_sample_states(noise):
    cfg = dataclasses.replace(WaveformConfig(), noise_pu=noise)
    P0, P1, P2, f, o, f_start, o_start, cur = _fault_case()
    fs = np.full(6, 5000.0)
    first, n_samples = -16, 120
    ref = sample_states([(0, P0), (f_start, P1), (o_start, P2)], n_samples, cfg,
                        rng=np.random.default_rng(21), dc=DcOffset(f, cur), full_scale=fs,
                        first_sample=first)
    synth = StepSynth(cfg, P0, current=cur, full_scale=fs, rng=np.random.default_rng(21))
    out = np.empty_like(ref)
    for i, n in enumerate(range(first, first + n_samples)):
        if np.any(f_start == n):
            synth.set_state(f_start == n, P1, n, inception=True)
        if np.any(o_start == n):
            synth.set_state(o_start == n, P2[o_start == n], n)
        out[:, i] = synth.sample(n)
    assert np.array_equal(out, ref)


def test_stepsynth_clear_dc_and_errors():
    cfg = dataclasses.replace(WaveformConfig(), noise_pu=0.0)
    P0, P1, P2, f, o, f_start, o_start, cur = _fault_case()
    s = StepSynth(cfg, P0, current=cur)
    s.set_state(np.array([True, True, False]), P1, 20, inception=True)
    assert np.all(s.dc_amp[2] == 0) and np.all(s.dc_amp[:2, 3:] == 0) and np.any(s.dc_amp[:2, :3] != 0)
    s.set_state(np.array([True, False, False]), P2, 30, clear_dc=True)
    assert np.all(s.dc_amp[0] == 0) and np.any(s.dc_amp[1] != 0)
    np.testing.assert_allclose(s.sample(31)[0], sine_samples(P2[0], 31), rtol=1e-12)
    with pytest.raises(PlantError, match="phasors must be"):
        s.set_state(np.array([True, False, False]), P2[:2], 40)
    with pytest.raises(PlantError, match="needs a random generator"):
        StepSynth(WaveformConfig(), P0)


def test_stepsynth_noise_mult_scales_each_episodes_noise():
    """``noise_mult``: each episode's noise times its factor (the training's noise range); three copies
    of one episode on one noise stream differ only by their factors 0, 1, 2.5."""
    from emulator.plant.waveforms import EpisodeNoise

    cfg = dataclasses.replace(WaveformConfig(), noise_pu=0.003)
    P0 = _fault_case()[0][:1].repeat(3, axis=0)
    fs = np.full(6, 5000.0)
    clean = StepSynth(dataclasses.replace(cfg, noise_pu=0.0), P0).block(0, 40)
    synth = StepSynth(cfg, P0, full_scale=fs, rng=EpisodeNoise(4, [7, 7, 7], 6), noise_mult=np.array([0, 1, 2.5]))
    noise = synth.block(0, 40) - clean
    assert np.array_equal(noise[:, 0], np.zeros_like(noise[:, 0])) and np.abs(noise[:, 1]).max() > 1.0
    np.testing.assert_allclose(noise[:, 2], 2.5 * noise[:, 1], rtol=1e-9, atol=1e-9)
    with pytest.raises(PlantError, match="noise_mult must be"):
        StepSynth(cfg, P0, full_scale=fs, rng=np.random.default_rng(0), noise_mult=np.array([1.0, -1, 1]))
