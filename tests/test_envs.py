"""The TaCoBench gymnasium environments on real Meta-World v3."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from taco_bench.cards.tasksets import METAWORLD_V3_TASKS, all_task_sets, load_task_set
from taco_bench.envs import NAMESPACE, TaskSetEnv, register_envs, single_task_id, task_set_id
from taco_bench.envs.goals import NUM_GOALS, task_goals

FIXED_ACTIONS = np.random.default_rng(123).uniform(-1, 1, size=(40, 4)).astype(np.float32)


def rollout(env, seed, actions=FIXED_ACTIONS):
    obs, info = env.reset(seed=seed)
    observations, rewards = [obs], []
    for action in actions:
        obs, reward, *_ = env.step(action)
        observations.append(obs)
        rewards.append(reward)
    return np.array(observations), np.array(rewards), info["goal_index"]


def test_namespace_covers_every_card():
    ids = set(register_envs())
    for card in all_task_sets():
        assert task_set_id(card) in ids
        assert all(single_task_id(task) in ids for task in card.tasks)
    assert ids <= {k for k in gym.registry if k.startswith(NAMESPACE + "/")}


@pytest.mark.slow
def test_check_env_on_every_registered_id():
    ids = sorted(k for k in gym.registry if k.startswith(NAMESPACE + "/"))
    assert len(ids) >= 20
    for env_id in ids:
        env = gym.make(env_id)
        # Rendering needs an OpenGL context that CI machines do not have.
        check_env(env.unwrapped, skip_render_check=True)
        env.close()


def test_same_seed_same_trajectory_different_seed_differs():
    env = gym.make("TaCoBench/MT10-v0")
    first = rollout(env, seed=7)
    again = rollout(env, seed=7)
    np.testing.assert_array_equal(first[0], again[0])
    np.testing.assert_array_equal(first[1], again[1])
    other = rollout(env, seed=8)
    assert not np.array_equal(first[0][0], other[0][0])
    fresh = gym.make("TaCoBench/MT10-v0")  # a new process-state makes no difference
    np.testing.assert_array_equal(rollout(fresh, seed=7)[0], first[0])


def test_goals_are_metaworlds_fixed_fifty():
    import metaworld

    ours = task_goals("drawer-close", 3)
    theirs = metaworld.MT1("drawer-close-v3", seed=3).train_tasks
    assert len(theirs) == NUM_GOALS == ours.rand_vecs.shape[0]
    for i, task in enumerate(theirs):
        np.testing.assert_array_equal(pickle.loads(task.data)["rand_vec"], ours.rand_vecs[i])
        rebuilt = pickle.loads(ours.metaworld_task(i).data)
        assert set(rebuilt) == set(pickle.loads(task.data))


def test_resets_draw_many_goals_all_from_the_fifty():
    env = gym.make("TaCoBench/reach-v0", goal_seed=5)
    fixed = {tuple(env.reset(options={"goal_index": g})[0][-3:]) for g in range(NUM_GOALS)}
    env.reset(seed=0)
    seen = {tuple(env.reset()[0][-3:]) for _ in range(30)}
    assert len(seen) >= 10
    assert seen <= fixed


def test_episode_is_150_steps_and_never_terminates():
    env = gym.make("TaCoBench/window-close-v0")
    env.reset(seed=0)
    for step in range(1, 151):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert not terminated
        assert "success" in info and info["task_name"] == "window-close"
        assert truncated == (step == 150)


def test_one_hot_id_in_observation():
    env = gym.make("TaCoBench/push-v0", one_hot=True, task_index=3, num_tasks=10)
    obs, info = env.reset(seed=0)
    assert obs.shape == (39 + 10,)
    np.testing.assert_array_equal(obs[-10:], np.eye(10)[3])
    assert info["task_index"] == 3
    obs, *_ = env.step(env.action_space.sample())
    np.testing.assert_array_equal(obs[-10:], np.eye(10)[3])
    assert obs in env.observation_space
    plain = gym.make("TaCoBench/push-v0").reset(seed=0)[0]
    np.testing.assert_array_equal(obs.shape[0] - 10, plain.shape[0])


def test_task_set_one_hot_follows_the_drawn_task():
    env = gym.make("TaCoBench/MT10-v0", one_hot=True)
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        assert obs[39 + info["task_index"]] == 1.0 and obs[39:].sum() == 1.0
        assert info["task_name"] == load_task_set("mt10").tasks[info["task_index"]]


@pytest.mark.slow
def test_task_distribution_is_honoured():
    probs = np.array([0.6, 0.3, 0.1])
    env = TaskSetEnv(("reach", "push", "door-open"), task_probs=probs)
    env.reset(seed=11)
    draws = 600
    counts = np.bincount([env.reset()[1]["task_index"] for _ in range(draws)], minlength=3)
    sd = np.sqrt(draws * probs * (1 - probs))
    assert np.all(np.abs(counts - draws * probs) < 4.5 * sd), counts
    env.set_task_probs([0.0, 0.0, 1.0])
    assert {env.reset()[1]["task_index"] for _ in range(5)} == {2}


def test_bad_task_distribution_is_refused():
    with pytest.raises(ValueError, match="one per task"):
        TaskSetEnv(("reach", "push"), task_probs=[1.0])
    with pytest.raises(ValueError, match=">= 0"):
        TaskSetEnv(("reach", "push"), task_probs=[1.0, -0.5])


def test_vector_env_sub_envs_have_distinct_streams_and_report_tasks():
    envs = gym.make_vec("TaCoBench/MT10-v0", num_envs=3, vectorization_mode="sync")
    obs, info = envs.reset(seed=[101, 202, 303])
    assert len({tuple(o) for o in obs}) == 3
    for _ in range(3):
        obs, _, _, _, info = envs.step(envs.action_space.sample())
        assert info["task_index"].shape == (3,) and info["_task_index"].all()
    again = gym.make_vec("TaCoBench/MT10-v0", num_envs=3, vectorization_mode="sync")
    np.testing.assert_array_equal(again.reset(seed=[101, 202, 303])[0], envs.reset(
        seed=[101, 202, 303])[0])


def test_a_new_task_set_card_registers_its_ids(card_root, clean_registry):
    (card_root / "envs" / "pair.toml").write_text(
        'name = "pair"\nenv_id = "Pair"\ndescription = "two tasks"\nsource = "ours"\n'
        'tasks = ["reach", "hammer"]\n'
    )
    ids = register_envs()
    assert {"TaCoBench/Pair-v0", "TaCoBench/hammer-v0"} <= set(ids)
    env = gym.make("TaCoBench/Pair-v0")
    assert env.reset(seed=0)[1]["task_name"] in ("reach", "hammer")


def _assert_same_step(got, want):
    for a, b in zip(got[:4], want[:4]):
        np.testing.assert_array_equal(a, b)
    assert set(got[4]) == set(want[4])
    for key, value in got[4].items():
        if key == "final_obs":
            np.testing.assert_array_equal(np.stack(value[got[4]["_final_obs"]]),
                                          np.stack(want[4][key][want[4]["_final_obs"]]))
        elif isinstance(value, dict):
            for inner, array in value.items():
                np.testing.assert_array_equal(array, want[4][key][inner])
        else:
            np.testing.assert_array_equal(value, want[4][key])


def test_episodes_placed_by_cost_give_the_numbers_of_one_process():
    """The async env moves episodes between its two workers at lockstep resets; what
    the caller sees must be exactly what a SyncVectorEnv gives, episode after episode
    (training resets inside a step, evaluation resets forced episodes explicitly)."""
    from taco_bench.envs.vector import make_vector_env

    def pair(autoreset):
        kwargs = dict(episode_length=12, goal_seed=0, autoreset=autoreset,
                      info_keys=("success", "task_index", "goal_index"))
        return (make_vector_env("TaCoBench/MT10-v0", 6, mode="async", workers=2, **kwargs),
                make_vector_env("TaCoBench/MT10-v0", 6, mode="sync", **kwargs))

    actions = np.random.default_rng(0).uniform(-1, 1, (60, 6, 4)).astype(np.float32)
    placed, one = pair(gym.vector.AutoresetMode.SAME_STEP)
    try:
        np.testing.assert_array_equal(placed.reset(seed=7)[0], one.reset(seed=7)[0])
        placements = set()
        for action in actions:
            _assert_same_step(placed.step(action), one.step(action))
            placements.add(tuple(placed.placement))
        assert len(placements) > 1, "no episode was ever moved: the test shows nothing"
        assert placed.get_attr("current_episode") == one.get_attr("current_episode")
        for mine, theirs in zip(placed.get_attr("np_random"), one.get_attr("np_random")):
            assert mine.bit_generator.state == theirs.bit_generator.state
    finally:
        placed.close()

    placed, one = pair(gym.vector.AutoresetMode.DISABLED)
    try:
        wave = [(slot, 3 * slot) for slot in (9, 1, 2, 0, 7, 4)]  # push and pick-place
        for envs in (placed, one):
            envs.set_attr("forced_episode", wave)
        np.testing.assert_array_equal(placed.reset()[0], one.reset()[0])
        assert tuple(placed.placement) != tuple(range(6))
        for action in actions[:12]:
            _assert_same_step(placed.step(action), one.step(action))
    finally:
        placed.close()


def test_async_results_outlive_the_next_step_and_actions_keep_their_dtype():
    """Steps travel through shared buffers that the next step overwrites: what a step
    returned must stay as it was. Actions of another dtype than the action space's go
    as they are (float64 actions give float64 arithmetic in Meta-World), so they too
    match SyncVectorEnv; actions of a wrong shape are refused with the shape needed."""
    from taco_bench.envs.vector import make_vector_env

    kwargs = dict(episode_length=8, goal_seed=0, info_keys=("success", "task_index"))
    sharded = make_vector_env("TaCoBench/MT10-v0", 4, mode="async", workers=2, **kwargs)
    one = make_vector_env("TaCoBench/MT10-v0", 4, mode="sync", **kwargs)
    try:
        sharded.reset(seed=3), one.reset(seed=3)
        rng = np.random.default_rng(1)
        previous = None
        for t in range(10):
            action = rng.uniform(-1, 1, (4, 4))  # float64
            if t % 2:
                action = action.astype(np.float32)
            result = sharded.step(action)
            _assert_same_step(result, one.step(action))
            if previous is not None:
                for returned, copy in zip(*previous):
                    np.testing.assert_array_equal(returned, copy)
            previous = (result[:4], [np.copy(array) for array in result[:4]])
        with pytest.raises(ValueError, match=r"shape \(4, 4\)"):
            sharded.step(np.zeros((3, 4), dtype=np.float32))
    finally:
        sharded.close()


def test_balanced_placement_is_a_permutation_that_evens_the_workers():
    from taco_bench.envs.placement import balanced_placement, step_cost

    tasks = ["push", "pick-place", "reach", "push", "window-open",
             "drawer-open", "button-press-topdown", "drawer-close", "window-close", "reach"]
    costs = [step_cost(task) for task in tasks]
    place = balanced_placement(costs, [5, 5])
    assert sorted(place) == list(range(10))
    loads = [sum(c for c, p in zip(costs, place) if p < 5),
             sum(c for c, p in zip(costs, place) if p >= 5)]
    assert max(loads) - min(loads) <= max(costs) / 2
    assert max(loads) < max(sum(costs[:5]), sum(costs[5:]))  # better than as drawn
    with pytest.raises(ValueError, match="3 costs"):
        balanced_placement([1.0, 2.0, 3.0], [2, 2])


def test_every_member_the_episode_interface_names_is_a_task_set_env_member():
    """envs/episodes.py reaches sub-envs by member name (gymnasium's vector API); a
    renamed member would only fail inside a worker process, mid-run."""
    from taco_bench.envs import episodes

    env = TaskSetEnv(tasks=("reach", "push"))
    env.reset(seed=0)
    for name in episodes.MEMBERS:
        assert hasattr(env, name), name
    envs = gym.vector.SyncVectorEnv([lambda: TaskSetEnv(tasks=("reach", "push"))] * 2)
    envs.reset(seed=[1, 2])
    episodes.force_episodes(envs, [(1, 7), (0, 3)])
    envs.reset()
    assert episodes.current_episodes(envs) == [(1, 7), (0, 3)]
    upcoming = episodes.settle_next_episodes(envs)
    envs.reset()
    assert episodes.current_episodes(envs) == upcoming  # settled, then started as drawn
    envs.close()
    env.close()


@pytest.mark.parametrize(("action", "message"), [
    (np.array([0.0, np.nan, 0.0, 0.0]), "must be finite"),
    (np.array([np.inf, 0.0, 0.0, 0.0]), "must be finite"),
    (np.zeros(3), "got shape \\(3,\\)"),
    (np.zeros((1, 4)), "got shape \\(1, 4\\)"),
    # other dtypes: object raised a TypeError inside numpy, bool and complex reached MuJoCo
    (np.array([0.0, None, 0.0, 0.0], dtype=object), "real numbers; got dtype object"),
    (np.array([True, False, True, False]), "real numbers; got dtype bool"),
    (np.zeros(4, dtype=complex), "real numbers; got dtype complex128"),
])
def test_bad_actions_are_refused_before_mujoco_sees_them(action, message):
    env = TaskSetEnv(tasks=("reach",))
    env.reset(seed=0)
    before = env._lent.data.qpos.copy()
    with pytest.raises(ValueError, match=message):
        env.step(action)
    assert np.array_equal(env._lent.data.qpos, before)  # the physics never stepped
    env.step(np.zeros(4, dtype=np.float32))  # and the env goes on
    env.close()


def test_the_written_out_task_names_are_the_installed_metaworlds():
    """Cards check task names against a list written out (so that loading a card does not
    import Meta-World): it must be the pinned Meta-World's own."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    assert tuple(sorted(n.removesuffix("-v3") for n in ALL_V3_ENVIRONMENTS)) == \
        METAWORLD_V3_TASKS


def test_mt50_is_metaworlds_mt50_in_its_order():
    from metaworld.env_dict import MT50_V3  # what metaworld.MT50().train_classes holds

    card = load_task_set("mt50")
    # the order of Meta-World's own MT50, so a one-hot index means the same task in both
    assert list(card.tasks) == [name.removesuffix("-v3") for name in MT50_V3]
    ids = set(register_envs())
    assert "TaCoBench/MT50-v0" in ids and all(single_task_id(t) in ids for t in card.tasks)
    env = gym.make("TaCoBench/MT50-v0", one_hot=True)
    obs, info = env.reset(seed=0)
    assert obs.shape == (39 + 50,) and obs[39 + info["task_index"]] == 1.0
    assert card.tasks[info["task_index"]] == info["task_name"]
    env.close()


def test_sub_envs_of_a_process_share_its_mujoco_envs_and_give_the_same_numbers():
    """Two sub-envs on the same tasks in turn borrow Meta-World envs from the process's
    pool (envs/pool.py), one per episode in flight, and run what one runs alone."""
    from taco_bench.envs.pool import POOL

    tasks, seed = ("reach", "push"), 7  # a goal seed no other test uses: its own envs
    actions = FIXED_ACTIONS[:10]
    order = [(0, 3), (1, 4), (0, 5), (1, 6)]

    def episode(env, slot, goal):
        env.forced_episode = (slot, goal)
        obs, _ = env.reset()
        return np.array([obs] + [env.step(a)[0] for a in actions])

    def built():
        return sum(n for (task, goal_seed, _), n in POOL.built().items() if goal_seed == seed)

    alone = TaskSetEnv(tasks=tasks, goal_seed=seed)
    reference = [episode(alone, slot, goal) for slot, goal in order]
    alone.close()
    before = built()
    a, b = TaskSetEnv(tasks=tasks, goal_seed=seed), TaskSetEnv(tasks=tasks, goal_seed=seed)
    got = [episode(env, slot, goal) for env, (slot, goal) in zip((a, b, b, a), order)]
    for ours, theirs in zip(got, reference):
        np.testing.assert_array_equal(ours, theirs)
    # a holds reach while b runs reach: a second reach; push once, then b's again
    assert built() - before <= 2 and built() <= 3
    a.close()
    b.close()


def test_the_pool_lends_what_was_given_back_and_the_last_user_closes_it():
    from taco_bench.envs.pool import TaskEnvPool

    class Env:
        closed = 0

        def close(self):
            Env.closed += 1

    pool = TaskEnvPool(keep_idle=0)
    pool.join()
    pool.join()
    first = pool.borrow("reach", Env)
    second = pool.borrow("reach", Env)  # the first is lent: a second is built
    pool.give_back("reach", first)
    assert pool.borrow("reach", Env) is first and pool.built() == {"reach": 2}
    pool.give_back("reach", first)
    pool.give_back("reach", second)
    pool.stock("push", Env)
    assert pool.built() == {"reach": 2, "push": 1}
    pool.leave()
    assert Env.closed == 0  # one user left
    pool.leave()
    assert Env.closed == 3 and pool.built() == {}


def test_the_last_user_out_keeps_the_most_recent_envs_for_the_next_one():
    from taco_bench.envs.pool import TaskEnvPool

    class Env:
        closed: list = []

        def __init__(self, name):
            self.name = name

        def close(self):
            Env.closed.append(self.name)

    pool = TaskEnvPool(keep_idle=2)
    pool.join()
    envs = {name: pool.borrow(name, lambda n=name: Env(n)) for name in ("a", "b", "c")}
    for name in ("b", "a", "c"):
        pool.give_back(name, envs[name])
    pool.leave()
    assert Env.closed == ["b"] and pool.built() == {"a": 1, "c": 1}  # the two latest kept
    pool.join()  # the next user of the process borrows them, building nothing
    assert pool.borrow("a", lambda: Env("new")) is envs["a"]
    assert pool.borrow("b", lambda: Env("new")).name == "new"
    assert pool.built() == {"a": 1, "b": 1, "c": 1}
    pool.leave()  # lent and never given back: forgotten, not closed twice
    assert Env.closed == ["b"] and pool.built() == {"c": 1}
