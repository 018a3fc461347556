"""The nested schedule: stage order from the relay tree, equal-height stages, frozen or updating."""

import pytest
import torch

from trainer.dqn import DQNAgent, DQNConfig
from trainer.nested import NestedConfig, stages_for, train_nested


def test_stage_order_is_post_order(quick_plant):
    assert stages_for(quick_plant, together=False) == [["R1"], ["R5"], ["R4"], ["R2"], ["R3"]]
    assert stages_for(quick_plant, together=True) == [["R1", "R5"], ["R4"], ["R2"], ["R3"]]


def test_freeze_trained_stops_or_keeps_updating_earlier_relays(quick_plant):
    from nestrelay.config import load_config

    cfg = load_config()
    dqn = DQNConfig.from_mapping({**cfg.section("dqn"), "learning_starts": 64})
    updates = {}
    for freeze in (True, False):
        ncfg = NestedConfig.from_dict({**cfg.section("nested"), "episodes_per_relay": 12, "freeze_trained": freeze})
        res = train_nested(quick_plant, dqn, ncfg, seed=1, progress=False, only=["R5", "R4"])
        assert res.stages == [["R5"], ["R4"]] and len(res.curves["R4"].reward) == 12
        updates[freeze] = res.agents["R5"].n_updates
    # same seed, so R5's own stage is identical; only the algorithm box (freeze false) keeps training it
    assert updates[True] > 0 and updates[False] > updates[True]


def test_nested_config_validation():
    with pytest.raises(ValueError, match="mix"):
        NestedConfig.from_dict({"mix_local": 0.9})
    with pytest.raises(ValueError, match="episodes_per_relay"):
        NestedConfig.from_dict({"episodes_per_relay": 0})
    with pytest.raises(ValueError, match="select_every"):
        NestedConfig.from_dict({"select_every": -1})
    with pytest.raises(ValueError, match="candidates"):
        NestedConfig.from_dict({"candidates": 0})
    with pytest.raises(ValueError, match="freeze_trained"):
        NestedConfig.from_dict({"candidates": 2, "freeze_trained": False})
    with pytest.raises(ValueError, match="tail_cycles"):
        NestedConfig.from_dict({"tail_cycles": -1.0})
    with pytest.raises(ValueError, match="phase_rotation"):
        NestedConfig.from_dict({"phase_rotation": True})
    assert NestedConfig.from_dict({"phase_rotation": ["R3"]}).phase_rotation == ("R3",)


def test_phase_rotation_names_known_relays(quick_plant):
    with pytest.raises(ValueError, match="unknown relay 'R9'"):
        train_nested(quick_plant, DQNConfig(), NestedConfig(phase_rotation=("R9",)), seed=0, progress=False)


def test_learning_window_cuts_the_stationary_tail(quick_plant):
    """With ``tail_cycles`` a learner stores fewer transitions per episode (it stops learning a few
    cycles after the last event) but still learns every episode."""
    from nestrelay.config import load_config

    cfg = load_config()
    dqn = DQNConfig.from_mapping({**cfg.section("dqn"), "learning_starts": 64, "n_step": 2})
    stored = {}
    for tail in (0.0, 1.0):
        ncfg = NestedConfig.from_dict({**cfg.section("nested"), "episodes_per_relay": 16, "tail_cycles": tail,
                                       "select_every": 0})
        res = train_nested(quick_plant, dqn, ncfg, seed=2, progress=False, only=["R5"])
        stored[tail] = res.agents["R5"].buffer.size
        assert len(res.curves["R5"].reward) == 16
    assert 0 < stored[1.0] < 0.7 * stored[0.0]


def test_remote_episodes_fail_the_owners_breaker(quick_plant):
    """mix_remote_fail: in a remote episode the breaker of the relay owning the faulted zone is stuck,
    so the learner meets that relay's backup clearing the fault; faults beyond the section have none."""
    import numpy as np

    from trainer.nested import training_scenarios

    mix = {"mix_local": 0.0, "mix_backup": 0.0, "mix_remote": 1.0, "mix_none": 0.0}
    for p_fail in (0.0, 1.0):
        cfg = NestedConfig.from_dict({**mix, "mix_remote_fail": p_fail})
        scen = training_scenarios(quick_plant, np.random.default_rng(3), 400, ["R2"], cfg)
        owned = scen.owner >= 0
        assert owned.any() and (~owned).any()
        stuck = scen.breaker_fail[np.flatnonzero(owned), scen.owner[owned]]
        assert stuck.all() if p_fail else not stuck.any()
        assert scen.breaker_fail.sum() == (owned.sum() if p_fail else 0)


def test_teacher_labels_come_with_the_large_margin_loss(quick_plant):
    from nestrelay.config import load_config

    cfg = load_config()
    ncfg = NestedConfig.from_dict({**cfg.section("nested"), "episodes_per_relay": 16, "select_every": 0})
    for weight in (0.0, 5.0):
        dqn = DQNConfig.from_mapping({**cfg.section("dqn"), "learning_starts": 64, "teacher_weight": weight,
                                      "teacher_margin": 2.0})
        buf = train_nested(quick_plant, dqn, ncfg, seed=2, progress=False, only=["R5"]).agents["R5"].buffer
        labels = buf.teacher_actions[: buf.size]
        if weight == 0:
            assert (labels == -1).all()
        else:   # every stored transition labelled with the teacher's action: holds and some sets
            assert labels.min() >= 0 and labels.max() <= 10 and (labels > 0).any() and (labels == 0).any()


def test_untrained_relays_act_by_the_teacher(quick_plant):
    import numpy as np

    from emulator.plant.scenarios import EvalClass
    from trainer.nested import Untrained, validation_failure
    from trainer.teacher import teacher_policies

    assert NestedConfig.from_dict({"untrained": "teacher"}).untrained is Untrained.TEACHER
    with pytest.raises(ValueError, match="untrained must be one of null, teacher"):
        NestedConfig.from_dict({"untrained": "greedy"})
    names = quick_plant.section.names
    scen = quick_plant.sampler.sample(np.random.default_rng(3), 60, cls=EvalClass.LOCAL_FAULT, relay="R5")
    teachers = teacher_policies(quick_plant)
    untrained = {i: teachers[n] for i, n in enumerate(names)}
    # no agents: with the null action every local fault goes uncleared; the teacher clears most
    assert validation_failure(quick_plant, {}, scen, 0).tolist() == [1.0]
    assert validation_failure(quick_plant, {}, scen, 0, untrained)[0] < 0.3
    # a learner that never trips fails the episodes where its upstream teacher backs it up early: the
    # rules blame the teacher (FP_EARLY_BACKUP), the validation counts the episode
    dead = DQNAgent(DQNConfig(), quick_plant.agent.n_obs, quick_plant.agent.n_actions)
    with torch.no_grad():
        for prm in dead.q.parameters():
            prm.zero_()
        dead.q.net[-1].bias[0] = 1.0                  # action 0 (count down, idle: nothing) everywhere
    others = {i: p for i, p in untrained.items() if names[i] != "R5"}
    assert validation_failure(quick_plant, {"R5": dead}, scen, 0, others)[0] > 0.5
    # in training the teacher for the untrained relays changes what a learner meets (other trips and ends)
    from nestrelay.config import load_config

    cfg = load_config()
    dqn = DQNConfig.from_mapping({**cfg.section("dqn"), "learning_starts": 64})
    sizes = {}
    for how in ("null", "teacher"):
        ncfg = NestedConfig.from_dict({**cfg.section("nested"), "episodes_per_relay": 16, "select_every": 0,
                                       "untrained": how})
        res = train_nested(quick_plant, dqn, ncfg, seed=2, progress=False, only=["R5"])
        sizes[how] = res.agents["R5"].n_transitions
    assert sizes["null"] != sizes["teacher"]


def test_through_fault_floor_keeps_the_through_fault_below_the_clip(quick_plant):
    """docs/relay_agent.md section 3a: with through_fault_clip_frac the current floor of a relay with
    downstream relays rises so its largest through-fault current (local faults in the zones below it)
    sits at that fraction of the clip; leaves keep norm_std_floor_i_pu."""
    import dataclasses

    import numpy as np

    from trainer.nested import fit_normalizer, through_fault_peak_pu
    from trainer.networks import input_step

    names = quick_plant.section.names
    peak = {r: through_fault_peak_pu(quick_plant, np.random.default_rng(0), 16, names.index(r)) for r in names}
    assert peak["R1"] == peak["R5"] == 0.0  # leaves
    # R4 sees R5's faults, R2 those of R1, R4 and R5; the feeder's fault levels: tens of pu
    assert peak["R4"] > peak["R2"] > peak["R3"] > 10.0
    agent = dataclasses.replace(quick_plant.agent, through_fault_clip_frac=0.9)
    assert agent.current_floor_pu(0.0) == agent.norm_std_floor_i_pu
    assert agent.current_floor_pu(peak["R4"]) == pytest.approx(peak["R4"] / (0.9 * agent.obs_clip))
    assert dataclasses.replace(agent, through_fault_clip_frac=0.0).current_floor_pu(peak["R4"]) == 1.0
    plant = dataclasses.replace(quick_plant, agent=agent)
    r4 = names.index("R4")
    norm = fit_normalizer(plant, np.random.default_rng(3), 16, r4)
    floor = through_fault_peak_pu(plant, np.random.default_rng(3), 16, r4) / (0.9 * agent.obs_clip)
    i_std = 1.0 / norm.inv_std[[0, 1, 2]]
    assert np.allclose(i_std, floor, rtol=1e-6)  # the floor binds: normal-operation spread is far below
    assert norm.step == input_step(agent.obs_clip, agent.input_levels)  # and the configured input grid


def test_outer_episodes_fail_a_grandchild_breaker(quick_plant):
    """mix_outer: the fault lies in a grandchild's zone and that grandchild's breaker is stuck, so the
    learner's child clears it as backup; relays without grandchildren get none (their mix renormalized)."""
    import numpy as np

    from trainer.nested import training_scenarios

    names = quick_plant.section.names
    relays = quick_plant.section.relays
    grand = {r: {g for c in relays[r].children for g in relays[c].children} for r in names}
    mix = {"mix_local": 0.0, "mix_backup": 0.0, "mix_remote": 0.5, "mix_none": 0.0, "mix_outer": 0.5}
    cfg = NestedConfig.from_dict(mix)
    for relay in names:
        scen = training_scenarios(quick_plant, np.random.default_rng(5), 200, [relay], cfg)
        stuck = scen.breaker_fail.any(axis=1)
        if grand[relay]:
            owners = {names[o] for o in scen.owner[stuck]}
            assert 60 < stuck.sum() < 140 and owners <= grand[relay]
            rows = np.flatnonzero(stuck)
            assert (scen.breaker_fail[rows, scen.owner[rows]]).all() and scen.breaker_fail[rows].sum() == len(rows)
        else:
            assert not stuck.any()                # remote only, mix_remote_fail 0
    with pytest.raises(ValueError, match="mix_none must be > 0"):
        NestedConfig.from_dict({**mix, "mix_remote": 0.0, "mix_outer": 1.0})
    with pytest.raises(ValueError, match="mix_outer must be 1"):
        NestedConfig.from_dict({**mix, "mix_outer": 0.6})


def test_learners_train_without_the_relay_rules(quick_plant):
    """The learners' plant has the relay rules off (docs/relay_agent.md section 4a): training on the
    preset's plant is the same run as on a plant without them, and the caller's plant keeps them."""
    from nestrelay.config import load_config
    from trainer.setup import without_rules

    cfg = load_config()
    dqn = DQNConfig.from_mapping({**cfg.section("dqn"), "learning_starts": 10**6, "eps_decay_episodes": 10**6})
    ncfg = NestedConfig.from_dict({**cfg.section("nested"), "episodes_per_relay": 32, "parallel_envs": 32,
                                   "select_every": 0, "candidates": 1, "mix_local": 0.0, "mix_backup": 0.0,
                                   "mix_remote": 0.0, "mix_none": 1.0})

    def run(plant):
        res = train_nested(plant, dqn, ncfg, seed=4, progress=False, only=["R5"])
        return list(res.curves["R5"].reward), res.agents["R5"].n_transitions

    assert quick_plant.calibration.sup_pu.min() > 0     # the caller's plant keeps its supervision
    assert run(quick_plant) == run(without_rules(quick_plant))


def test_a_learner_pickup_leaves_the_teacher_of_untrained_relays_alone(quick_plant):
    """``[teacher] learner_pickup_mult_relay`` changes a relay's teacher for its own learner only: a
    downstream learner trained beside the teacher acting for that relay, untrained, trains to the byte
    as without it (``pickup_mult_relay``, which moves that teacher too, does not)."""
    import dataclasses

    from nestrelay.config import load_config

    cfg = load_config()
    dqn = DQNConfig.from_mapping({**cfg.section("dqn"), "learning_starts": 64})
    nets = {}
    ncfg = NestedConfig.from_dict({**cfg.section("nested"), "episodes_per_relay": 16, "select_every": 0,
                                   "untrained": "teacher"})
    for how, extra in (("none", {}), ("label", {"learner_pickup_mult_relay": {"R4": 0}}),
                       ("both", {"pickup_mult_relay": {"R4": 0}}),
                       ("own", {"learner_pickup_mult_relay": {"R5": 0}})):
        plant = dataclasses.replace(quick_plant, teacher=dataclasses.replace(quick_plant.teacher, **extra))
        agent = train_nested(plant, dqn, ncfg, seed=2, progress=False, only=["R5"]).agents["R5"]
        nets[how] = (agent.n_transitions, [p.detach().clone() for p in agent.q.parameters()])

    def same(a, b):
        return a[0] == b[0] and all(torch.equal(x, y) for x, y in zip(a[1], b[1], strict=True))

    assert same(nets["none"], nets["label"])
    assert not same(nets["none"], nets["both"])   # R4, its backup, without a pickup: other backup trips
    assert not same(nets["none"], nets["own"])     # R5's own teacher without a pickup: other labels


def test_a_run_repeats_bit_for_bit(quick_plant):
    """The same seed and config train the same policies, curves and checks, bit for bit (two stacked
    candidates with model selection and early stopping, the learners' stage of R5)."""
    from nestrelay.config import load_config

    cfg = load_config()
    dqn = DQNConfig.from_mapping({**cfg.section("dqn"), "learning_starts": 64})
    ncfg = NestedConfig.from_dict({**cfg.section("nested"), "episodes_per_relay": 48, "parallel_envs": 8,
                                   "candidates": 2, "select_every": 8, "select_episodes": 8, "select_patience": 8})
    runs = [train_nested(quick_plant, dqn, ncfg, seed=4, progress=False, only=["R5"]) for _ in range(2)]
    a, b = (r.agents["R5"] for r in runs)
    assert all(torch.equal(v, b.q.state_dict()[k]) for k, v in a.q.state_dict().items()) and a.n_updates > 0
    assert runs[0].curves == runs[1].curves and runs[0].validation_history == runs[1].validation_history
    # early stopping: the stage ends at the first check where its best (over both candidates) has stood
    # select_patience episodes without being bettered, else at episodes_per_relay
    hist = runs[0].validation_history["R5"]
    checked = sorted({e for _, e, _ in hist})
    best, best_ep, stop = float("inf"), 0, 48
    for e in checked:
        score = min(s for _, at, s in hist if at == e)
        best, best_ep = (score, e) if score < best else (best, best_ep)
        if e - best_ep >= 8:
            stop = e
            break
    assert checked[-1] == stop == len(runs[0].curves["R5"].reward)
    assert {c for c, _, _ in hist} == {0, 1} and stop < 48   # this seed stops early


def test_checks_start_at_select_start(quick_plant):
    from nestrelay.config import load_config

    cfg = load_config()
    dqn = DQNConfig.from_mapping({**cfg.section("dqn"), "learning_starts": 64})
    ncfg = NestedConfig.from_dict({**cfg.section("nested"), "episodes_per_relay": 40, "parallel_envs": 8,
                                   "candidates": 1, "select_every": 8, "select_episodes": 8, "select_patience": 0,
                                   "select_start": 24})
    run = train_nested(quick_plant, dqn, ncfg, seed=4, progress=False, only=["R5"])
    assert sorted({e for _, e, _ in run.validation_history["R5"]}) == [24, 32, 40]
    with pytest.raises(ValueError, match="nested.select_start must be >= 0"):
        NestedConfig.from_dict({"select_start": -1})


def test_stacked_candidates_validate_in_one_simulation_as_alone(quick_plant):
    """The candidates of a stage validate in one simulation of copies of the episodes, each on the
    episode noise it would meet alone: each candidate's score equals its split-off network's alone."""
    import numpy as np

    from emulator.plant.scenarios import EvalClass
    from trainer.nested import validation_failure
    from trainer.teacher import teacher_policies

    names = quick_plant.section.names
    scen = quick_plant.sampler.sample(np.random.default_rng(4), 40, cls=EvalClass.LOCAL_FAULT, relay="R5")
    teachers = teacher_policies(quick_plant)
    others = {i: teachers[n] for i, n in enumerate(names) if n != "R5"}
    stacked = DQNAgent(DQNConfig(), quick_plant.agent.n_obs, quick_plant.agent.n_actions, seed=[1, 2, 7])
    together = validation_failure(quick_plant, {"R5": stacked}, scen, 5, others, ["R5"])
    alone = [validation_failure(quick_plant, {"R5": stacked.candidate(c)}, scen, 5, others)[0] for c in range(3)]
    assert together.tolist() == alone and len(set(alone)) > 1


def test_train_noise_range_is_checked():
    assert NestedConfig.from_dict({"train_noise_pu": [0.002, 0.01]}).train_noise_pu == (0.002, 0.01)
    for bad in ([0.01, 0.002], [0.002], [-0.1, 0.2], [0.0, 1.5], ["a", "b"]):
        with pytest.raises(ValueError, match="nested.train_noise_pu must be"):
            NestedConfig.from_dict({"train_noise_pu": bad})


def test_learning_curves_of_seeds_that_stopped_at_different_episodes():
    """Early stopping: seeds train different numbers of episodes; each episode's mean is over the seeds
    that trained it."""
    from types import SimpleNamespace

    from nestrelay.pipeline import learning_curves
    from trainer.nested import RelayCurve

    a = SimpleNamespace(curves={"R5": RelayCurve([1.0] * 30, [True] * 10 + [False] * 20)}, validation={"R5": 0.0},
                        validation_history={})
    b = SimpleNamespace(curves={"R5": RelayCurve([3.0] * 25, [False] * 25)}, validation={"R5": float("nan")},
                        validation_history={})
    c = learning_curves([a, b], ["R5"])["R5"]
    assert c["episodes"] == 30 and c["seeds_training"] == [2] * 25 + [1] * 5
    assert c["reward_mean"] == [2.0] * 25 + [1.0] * 5 and c["reward_std"][:25] == [1.0] * 25
    assert len(c["failure_rate_mean"]) == 30 - 20 + 1 and c["validation_failure_rate"] == [0.0, None]
