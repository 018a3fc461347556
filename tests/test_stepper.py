"""The plant as a stepping source (emulator/plant/stepper.py) and the per-episode noise behind it."""

import numpy as np
import pytest

from emulator.plant.scenarios import EvalClass
from emulator.plant.stepper import PlantStepper
from emulator.plant.types import PlantError
from emulator.plant.waveforms import EpisodeNoise, RecordedNoise


def _stepper(plant):
    cal = plant.calibration
    return PlantStepper(plant.solver, plant.section, plant.waveform, cal.full_scale, cal.present)


def _noise(plant, seed, ids):
    return EpisodeNoise(seed, ids, 6 * len(plant.section.names), first_sample=-plant.samples_per_cycle)


def test_episode_noise_does_not_depend_on_blocks_or_batch():
    a = EpisodeNoise(5, [3, 9, 4], 6, first_sample=-16, chunk=7)
    whole = a.block(-16, 100)
    b = EpisodeNoise(5, [9], 6, first_sample=-16, chunk=64)
    parts = np.concatenate([b.block(-16, 1), b.block(1, 2), b.block(2, 50), b.block(50, 100)])
    assert np.array_equal(whole[:, 1], parts[:, 0])
    with pytest.raises(PlantError, match="requested"):
        b.block(10, 20)          # behind the stream


def test_recorded_noise_replays_the_streams_in_any_column_order():
    whole = EpisodeNoise(5, [3, 9, 4], 6, first_sample=-16, chunk=7).block(-16, 100)
    rec = RecordedNoise(whole[:, [1, 1, 0]], first_sample=-16)   # streams 9, 9, 3
    parts = np.concatenate([rec.block(-16, 1), rec.block(1, 60), rec.block(60, 100)])
    assert np.array_equal(parts, whole[:, [1, 1, 0]]) and len(rec) == 3 and rec.channels == 6
    with pytest.raises(PlantError, match="the recording ends at 99"):
        rec.block(100, 101)
    with pytest.raises(PlantError, match=r"must be \(K, B, C\)"):
        RecordedNoise(whole[:, 0])


def test_blocks_equal_samples_one_by_one_through_inception_and_an_opening(quick_plant):
    """The emulator's blocks of samples (inception applied inside, a breaker opening between blocks,
    a rewind after a trip) give bit for bit the codes the batched simulator's one-sample steps give."""
    plant = quick_plant
    scen = plant.sampler.sample(np.random.default_rng(2), 4, cls=EvalClass.LOCAL_FAULT, relay="R4")
    f = scen.fault_step
    owner = int(scen.owner[0])
    ids = np.arange(4)
    one, blk = _stepper(plant), _stepper(plant)
    pre1 = one.reset(scen, _noise(plant, 11, ids))
    pre2 = blk.reset(scen, _noise(plant, 11, ids))
    assert np.array_equal(pre1, pre2)
    n_open = int(f.max()) + 20          # every episode's breaker of its owner opens at this step
    opening = np.zeros((4, len(plant.section.names)), bool)
    opening[np.arange(4), scen.owner] = True
    steps = []
    for n in range(n_open + 40):
        steps.append(one.codes(n, n + 1)[0])
        if n == n_open:
            one.end_step(n, opening)
        else:
            one.end_step(n)
    ref = np.stack(steps)
    got = [blk.codes(0, 5), blk.codes(5, n_open - 3)]
    blk.rewind(n_open - 10)            # a trip at n_open - 11: samples taken again from n_open - 10
    got[-1] = got[-1][: n_open - 10 - 5]
    got.append(blk.codes(n_open - 10, n_open + 1))
    blk.end_step(n_open, opening)
    got.append(blk.codes(n_open + 1, n_open + 40))
    assert np.array_equal(np.concatenate(got), ref)
    assert (blk.cleared_step == n_open).all() and (blk.cleared_by == owner).all() or owner < 0
    with pytest.raises(PlantError, match="cannot rewind"):
        blk.rewind(n_open)             # behind the opening: the states changed since


def test_evaluation_does_not_depend_on_its_batch_size(quick_plant):
    """Each episode has its own noise stream and ends on its own: the record of a draw is the same
    whether its episodes run 1000 or 7 at a time."""
    from trainer import evaluate as ev

    plant = quick_plant
    scen, _, s = ev.table_draw(plant, "local_fault", 20, 100)
    bank = ev.ThresholdBank(plant, np.full(5, 5.0), np.array([0, 16, 32, 16, 0]))
    big = ev._batched(plant, bank, scen, ev.EvalConfig(batch=1000), s)
    small = ev._batched(plant, bank, scen, ev.EvalConfig(batch=7), s)
    for f in ("trip_step", "cleared_step", "cleared_by", "primary_fail_step"):
        assert np.array_equal(getattr(big.record, f), getattr(small.record, f)), f
    assert (big.record.trip_step >= 0).any()
