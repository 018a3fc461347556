import numpy as np
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

from trainer.env import RelayEnv, RelayParallelEnv
from trainer.setup import without_rules as unsupervised

# these tests arm in normal operation, where the supervision (docs section 4a) would hold the counter


def test_gymnasium_env_passes_checker(quick_plant):
    env = RelayEnv(quick_plant, "R5", policies={"R4": lambda obs: 0})
    check_env(env, skip_render_check=True)


def test_gymnasium_env_is_seeded_by_reset(quick_plant):
    env = RelayEnv(quick_plant, "R5")
    a, _ = env.reset(seed=3)
    steps_a = [env.step(0)[0] for _ in range(40)]
    b, _ = env.reset(seed=3)
    steps_b = [env.step(0)[0] for _ in range(40)]
    assert np.array_equal(a, b) and all(np.array_equal(x, y) for x, y in zip(steps_a, steps_b, strict=True))


def test_pettingzoo_parallel_env_passes_api_test(quick_plant):
    parallel_api_test(RelayParallelEnv(quick_plant), num_cycles=200)


def test_trip_terminates_and_rewards_follow_table_iii(quick_plant):
    quick_plant = unsupervised(quick_plant)
    env = RelayEnv(quick_plant, "R5")
    obs, info = env.reset(seed=1)
    # set 1, then countdown: the trip comes at the tick-th countdown, before any fault (fault_step >= 8)
    tick = quick_plant.agent.tick
    _, r0, term0, _, _ = env.step(1)
    for _ in range(tick - 1):
        assert not env.step(0)[2]
    _, r1, term1, _, step_info = env.step(0)
    assert not term0 and term1 and step_info["trip"]
    rw = quick_plant.reward
    assert r0 == rw.normal_hold - rw.arm_cost and r1 == rw.normal_trip   # set 1 with no fault: arm cost


def test_arm_cost_only_charges_setting_a_counter_without_fault(quick_plant):
    import dataclasses

    plant = dataclasses.replace(unsupervised(quick_plant), reward=dataclasses.replace(quick_plant.reward, arm_cost=3.0))
    env = RelayEnv(plant, "R5")
    env.reset(seed=1)
    _, r_set, *_ = env.step(5)      # arming with no fault present: hold +3 minus the cost
    _, r_hold, *_ = env.step(10)    # reset: a plain hold
    assert r_set == plant.reward.normal_hold - 3.0 and r_hold == plant.reward.normal_hold

