"""The Gymnasium environments (cegt.envs): compliance, the vector contract, seeding, bad input."""

from __future__ import annotations

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import AutoresetMode  # noqa: E402
from gymnasium.vector.utils import batch_space  # noqa: E402

from cegt.envs import ENV_IDS, EnvError  # noqa: E402
from cegt.envs.observe import FASTER, IDLE, LANE_LEFT, SLOWER  # noqa: E402

# A small road and short episodes keep every test to a few seconds.
SMALL = {"vehicles_count": 8, "duration": 3.0, "simulation_frequency": 5}


def make_vec(n, config=None, **kw):
    return gym.make_vec("cegt/Highway-v0", num_envs=n, vectorization_mode="vector_entry_point",
                        config={**SMALL, **(config or {})}, **kw)


def rollout(env, actions, seed):
    """(observations, rewards, terminated, truncated) of a vector env under `actions`
    (steps, num_envs)."""
    obs, _ = env.reset(seed=seed)
    out = [[obs], [], [], []]
    for a in actions:
        obs, r, te, tr, _ = env.step(a)
        for k, value in enumerate((obs, r, te, tr)):
            out[k].append(value)
    return [np.stack(part) for part in out]


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_check_env_every_id(env_id):
    env = gym.make(env_id, render_mode="rgb_array", config={"duration": 3.0})
    check_env(env.unwrapped, skip_render_check=False)
    frame = env.unwrapped.render()
    assert frame.dtype == np.uint8 and frame.shape == (150, 600, 3)


@pytest.mark.parametrize("observation", [{"type": "TimeToCollision", "horizon": 5},
                                         {"type": "Kinematics", "absolute": True,
                                          "features": ["presence", "x", "vx", "cos_h"]}])
@pytest.mark.parametrize("action", [{"type": "ContinuousAction"},
                                    {"type": "DiscreteMetaAction", "lateral": False}])
def test_check_env_other_spaces(observation, action):
    env = gym.make("cegt/Case2-v0", config={"observation": observation, "action": action})
    check_env(env.unwrapped)


def test_vector_spaces_and_dtypes():
    env = make_vec(4)
    assert env.num_envs == 4
    assert env.observation_space == batch_space(env.single_observation_space, 4)
    assert env.action_space == batch_space(env.single_action_space, 4)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (4, 5, 5)
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert reward.dtype == np.float64 and reward.shape == (4,)
    assert terminated.dtype == np.bool_ and truncated.dtype == np.bool_
    assert info["speed"].shape == (4,) and info["_speed"].all()


def test_single_env_is_vector_env_zero():
    """Env 0 of a vector env seeded s is the single env seeded s, across an episode's end."""
    vec = make_vec(3, autoreset_mode="SAME_STEP")
    single = gym.make("cegt/Highway-v0", config=SMALL).unwrapped
    rng = np.random.default_rng(1)
    actions = rng.integers(0, 5, size=(7, 3))
    obs_v, _ = vec.reset(seed=11)
    obs_s, _ = single.reset(seed=11)
    np.testing.assert_array_equal(obs_v[0], obs_s)
    for a in actions:
        obs_v, r_v, te_v, tr_v, info = vec.step(a)
        obs_s, r_s, te_s, tr_s, _ = single.step(int(a[0]))
        assert (r_v[0], te_v[0], tr_v[0]) == (r_s, te_s, tr_s)
        if te_s or tr_s:
            np.testing.assert_array_equal(info["final_obs"][0], obs_s)
            obs_s, _ = single.reset()
        np.testing.assert_array_equal(obs_v[0], obs_s)


def test_num_envs_independence():
    """An env's episodes depend on (seed, env index, episode), not on how many envs run."""
    rng = np.random.default_rng(2)
    actions = rng.integers(0, 5, size=(8, 6))
    small = rollout(make_vec(2), actions[:, :2], seed=5)
    large = rollout(make_vec(6), actions, seed=5)
    for a, b in zip(small, large, strict=True):
        np.testing.assert_array_equal(a, b[:, :2])
    assert large[3].any()  # the episodes (3 steps) ended and restarted within the rollout


def test_seeding():
    actions = np.full((4, 3), IDLE)
    a = rollout(make_vec(3), actions, seed=7)
    b = rollout(make_vec(3), actions, seed=7)
    c = rollout(make_vec(3), actions, seed=8)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])
    assert not np.array_equal(a[0][0, 0], a[0][0, 1])  # envs of one seed differ


def test_autoreset_next_step():
    env = make_vec(2)
    obs0, _ = env.reset(seed=3)
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(np.array([IDLE, IDLE]))
    assert truncated.all()  # duration 3 s at 1 Hz
    obs, reward, terminated, truncated, info = env.step(np.array([FASTER, FASTER]))
    assert (reward == 0).all() and not terminated.any() and not truncated.any()
    assert (info["episode"] == 1).all()
    fresh = make_vec(2).unwrapped
    fresh.reset(seed=3)
    first, _ = fresh.core.reset(np.ones(2, bool))  # episode 1 of each env
    np.testing.assert_array_equal(obs, first[:, 0])


def test_autoreset_same_step():
    env = make_vec(2, autoreset_mode=AutoresetMode.SAME_STEP)
    env.reset(seed=3)
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(np.array([IDLE, IDLE]))
    assert truncated.all() and info["_final_obs"].all()
    assert (info["episode"] == 1).all()  # already the next episode's first observation
    assert (info["final_info"]["episode"] == 0).all()
    assert not np.array_equal(info["final_obs"], obs)
    obs, reward, terminated, truncated, info = env.step(np.array([IDLE, IDLE]))
    assert not truncated.any() and (reward != 0).all()


def test_autoreset_disabled_and_reset_mask():
    env = make_vec(3, autoreset_mode="disabled")
    env.reset(seed=4)
    for _ in range(2):
        obs, *_ = env.step(np.full(3, IDLE))
    mask = np.array([True, False, True])
    new, info = env.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(new[1], obs[1])  # the unmasked env drives on
    assert info["_episode"].tolist() == mask.tolist()
    assert info["episode"][mask].tolist() == [1, 1]
    assert env.unwrapped.core.steps.tolist() == [0, 2, 0]
    with pytest.raises(EnvError, match="reset_mask"):
        env.reset(options={"reset_mask": np.zeros(3, bool)})
    with pytest.raises(EnvError, match="reset_mask"):
        env.reset(options={"reset_mask": np.ones(2, bool)})
    with pytest.raises(EnvError, match="partial reset_mask"):
        env.reset(seed=1, options={"reset_mask": mask})


def test_the_action_drives_the_ego():
    env = gym.make("cegt/Highway-v0", config={**SMALL, "duration": 20.0,
                                              "traffic": "idm"}).unwrapped
    env.reset(seed=0)
    for _ in range(6):
        *_, info = env.step(FASTER)
    fast = info["speed"]
    env.reset(seed=0)
    for _ in range(6):
        *_, info = env.step(SLOWER)
    assert fast == pytest.approx(30.0, abs=1.0) and info["speed"] == pytest.approx(20.0, abs=1.0)
    env.reset(seed=0)
    world = env.core.world
    lane = int(world.state.lane[0, world.options.ego])
    env.step(LANE_LEFT if lane < 2 else 2)
    assert int(world.state.target_lane[0, world.options.ego]) == (lane + 1 if lane < 2 else 1)


def test_traffic_mix_and_drivers():
    env = make_vec(4, {"traffic": "cegt", "drivers": {"share": 0.5, "background": "idm"}})
    env.reset(seed=0)
    world = env.unwrapped.core.world
    assert world.drivers == ("agent", "cegt", "idm")
    ego = world.options.ego
    assert (world.codes[:, ego] == 0).all()
    others = np.delete(world.codes, ego, axis=1)
    assert set(np.unique(others)) == {1, 2}
    env.step(np.full(4, IDLE))


def test_paper_reward_is_the_engine_reward():
    env = gym.make("cegt/Case1-v0", config={"reward_type": "paper"}).unwrapped
    env.reset(seed=0)
    world = env.core.world
    before = world.state.cum_reward[0, world.options.ego]
    _, reward, *_ = env.step(IDLE)
    after = world.state.cum_reward[0, world.options.ego]
    assert reward == pytest.approx(after - before, rel=1e-12)


def test_kinematics_rows():
    env = gym.make("cegt/Highway-v0", config={**SMALL, "observation": {
        "type": "Kinematics", "vehicles_count": 4, "normalize": False,
        "see_behind": True}}).unwrapped
    obs, _ = env.reset(seed=0)
    assert obs[0, 0] == 1.0  # the ego's row: present, absolute
    world = env.core.world
    assert obs[0, 1] == pytest.approx(world.state.x[0, world.options.ego])
    present = obs[1:, 0] == 1
    assert present.all()
    assert (np.diff(np.abs(obs[1:, 1])) >= 0).all()  # nearest first, relative x


def test_time_to_collision_grid():
    env = gym.make("cegt/Case1-v0", config={"observation": {"type": "TimeToCollision",
                                                            "horizon": 6}}).unwrapped
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3, 3, 6)
    assert set(np.unique(obs)) <= {0.0, 0.5, 1.0}
    assert (obs[:, 0] == 1).all() and (obs[:, 2] == 1).all()  # one lane: no left, no right


@pytest.mark.parametrize("config, field", [
    ({"traffic": "greedy"}, "traffic"),
    ({"observation": {"type": "Grayscale"}}, "observation"),
    ({"action": {"type": "MultiAgentAction"}}, "action"),
    ({"observation": {"type": "Kinematics", "features": ["x", "speed"]}}, "features"),
    ({"policy_frequency": 3}, "policy_frequency"),
    ({"vehicles_cont": 3}, "vehicles_cont"),
    ({"drivers": {"share": 2.0}}, "drivers.share"),
])
def test_bad_configuration(config, field):
    with pytest.raises(EnvError, match=field.replace(".", r"\.")) as err:
        gym.make("cegt/Highway-v0", config=config)
    assert "allowed" in str(err.value) or "must" in str(err.value)


def test_bad_num_envs():
    with pytest.raises(EnvError, match="num_envs = 0: must be an integer in 1"):
        make_vec(0)


@pytest.mark.parametrize("action, match", [(5, "out of range; allowed 0..4"),
                                           (np.array([1, 2]), "must be an integer of shape")])
def test_bad_discrete_action(action, match):
    env = gym.make("cegt/Case1-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(EnvError, match=match):
        env.step(action)


def test_bad_continuous_and_vector_actions():
    env = gym.make("cegt/Case2-v0", config={"action": {"type": "ContinuousAction"}}).unwrapped
    env.reset(seed=0)
    with pytest.raises(EnvError, match=r"out of range; each component must be in \[-1, 1\]"):
        env.step(np.array([1.5, 0.0]))
    with pytest.raises(EnvError, match=r"shape \(2,\)"):
        env.step(np.array([0.5]))
    vec = make_vec(3)
    vec.reset(seed=0)
    with pytest.raises(EnvError, match=r"actions = .*shape \(3,\)"):
        vec.step(np.array([1, 1]))


def test_draws_with_a_clock_per_run():
    """Draws of runs at their own steps: the compiled rows equal cegt.random's numpy hash, and
    each run's draws are those it gets at that step in a batch of one step."""
    from cegt.random import Draws, Purpose, normal, uniform

    runs, steps = np.array([3, 7, 1 << 24]), np.array([0, 5, 12])
    draws = Draws(9, runs, 4, steps)
    for purpose in (Purpose.STRATEGY, Purpose.COOPERATION):
        np.testing.assert_array_equal(draws.uniform(purpose),
                                      uniform(9, runs[:, None], steps[:, None], np.arange(4),
                                              purpose))
    np.testing.assert_array_equal(draws.normal(Purpose.CAUSAL_NOISE),
                                  normal(9, runs[:, None], steps[:, None], np.arange(4),
                                         Purpose.CAUSAL_NOISE))
    for b in range(3):
        alone = Draws(9, runs[b:b + 1], 4, int(steps[b]))
        np.testing.assert_array_equal(alone.normal(Purpose.CAUSAL_NOISE)[0],
                                      draws.normal(Purpose.CAUSAL_NOISE)[b])


def test_ego_driver_drives_the_ego_instead_of_the_actions():
    base = {**SMALL, "traffic": "cegt"}
    agent = gym.make("cegt/Highway-v0", config=base).unwrapped
    idm = gym.make("cegt/Highway-v0", config={**base, "ego_driver": "idm"}).unwrapped
    agent.reset(seed=0)
    idm.reset(seed=0)
    world = idm.core.world
    assert world.drivers == ("agent", "cegt", "idm")
    assert world.codes[0, world.options.ego] == 2
    speeds = [(agent.step(IDLE)[4]["speed"], idm.step(FASTER)[4]["speed"]) for _ in range(2)]
    assert speeds[-1][0] != speeds[-1][1]
    again = gym.make("cegt/Highway-v0", config={**base, "ego_driver": "idm"}).unwrapped
    again.reset(seed=0)
    assert [again.step(SLOWER)[4]["speed"] for _ in range(2)] == [s[1] for s in speeds]


def test_cem_example_learns_and_plots(tmp_path):
    import json
    import sys
    from pathlib import Path

    from PIL import Image

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from examples import cem_highway

    result = cem_highway.main(["--out", str(tmp_path), "--iterations", "2", "--population", "4",
                               "--episodes", "1", "--duration", "3"])
    saved = json.loads((tmp_path / "cem.json").read_text())
    assert saved == json.loads(json.dumps(result))
    assert [c["iteration"] for c in saved["curve"]] == [0, 1]
    assert all(c["best"] >= c["mean"] for c in saved["curve"])
    assert set(saved["baselines"]) == {"idle", "cegt", "egt", "nash", "stackelberg", "idm"}
    assert all(np.isfinite(v) for v in saved["baselines"].values())
    with Image.open(tmp_path / "cem.png") as image:
        assert image.size[0] > 300


def test_continuous_lane_change_and_leaving_the_road():
    config = {**SMALL, "action": {"type": "ContinuousAction"}, "offroad_terminal": True,
              "lanes_count": 2}
    env = gym.make("cegt/Highway-v0", config=config).unwrapped
    env.reset(seed=0)
    world = env.core.world
    ego = world.options.ego
    lane = int(world.state.lane[0, ego])
    # Positive steering past the threshold is a change to the right (toward lane 0).
    steer = 0.9 if lane == 1 else -0.9
    _, reward, terminated, _, _ = env.step(np.array([0.0, steer], np.float32))
    assert not terminated and int(world.state.target_lane[0, ego]) == 1 - lane
    env.reset(seed=0)
    off = -0.9 if lane == 1 else 0.9  # beyond the outermost lane on the other side
    _, reward, terminated, _, info = env.step(np.array([0.0, off], np.float32))
    assert terminated and reward == 0.0 and info["rewards_on_road_reward"] == 0.0
    assert int(world.state.target_lane[0, ego]) == lane


def test_vector_render_gives_a_frame_per_env():
    env = make_vec(2, render_mode="rgb_array")
    env.reset(seed=0)
    frames = env.render()
    assert len(frames) == 2 and all(f.shape == (150, 600, 3) for f in frames)
    assert not np.array_equal(frames[0], frames[1])


def _episode_steps(env_id, num_envs, config, actions, mode):
    """Observations, rewards, terminated, truncated of a vector env rollout, its infos' speeds,
    and the final engine state's arrays."""
    from cegt.simulate import lateral

    env = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point",
                       config=config, autoreset_mode=mode)
    obs, _ = env.reset(seed=21)
    out = [obs]
    for a in actions:
        obs, r, te, tr, info = env.step(a)
        out += [obs, r, te, tr, info["speed"]]
    world = env.unwrapped.core.world
    s = world.state
    y, vy, _ = lateral(world.config, s.lane, s.target_lane, s.lc_elapsed)
    out += [*world.lateral(), y, vy]  # the env's (changing vehicles only) and the engine's
    out += [s.step, s.x, s.v, s.a, s.lane, s.target_lane, s.lc_elapsed, s.cum_reward, s.c_bar,
            s.c_low, s.c_high, s.total_reward_sum, s.moments.m2_p, s.moments.c_pr,
            s.contact_keys]
    return out, world.compiled


@pytest.mark.parametrize("env_id, config, mode, partial", [
    ("cegt/Highway-v0", {**SMALL, "traffic": "cegt", "drivers": {"share": 0.5,
                                                                 "background": "idm"}},
     "SAME_STEP", True),
    ("cegt/Case1-v0", {"reward_type": "paper", "traffic": "egt"}, "NEXT_STEP", True),
    ("cegt/Case1-v0", {"traffic": "stackelberg"}, "SAME_STEP", True),  # styles of restarts
    ("cegt/Highway-v0", {**SMALL, "traffic": "nash", "ego_driver": "stackelberg",
                         "observation": {"type": "TimeToCollision"}}, "NEXT_STEP", False),
    ("cegt/Ring-v0", {"duration": 4.0, "action": {"type": "ContinuousAction"},
                      "simulation_frequency": 5}, "SAME_STEP", False),
])
def test_compiled_env_equals_the_numpy_env(monkeypatch, env_id, config, mode, partial):
    """The envs stepped on the compiled phases (fused.Loop, a clock per row) give the bits of
    the numpy step (simulate.step): observations, rewards, ends and the state, across partial
    restarts (crashes) and whole ones."""
    from cegt import fused

    env = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point",
                       config=config)
    rng = np.random.default_rng(4)
    space = env.single_action_space
    if isinstance(space, gym.spaces.Discrete):
        actions = rng.integers(0, space.n, size=(9, 3))
        actions[:4, 1] = FASTER  # into the traffic: a crash, that row restarts alone
    else:
        actions = rng.uniform(-1, 1, size=(9, 3, space.shape[0]))
    compiled, on = _episode_steps(env_id, 3, config, actions, mode)
    monkeypatch.setattr(fused, "supports", lambda *args: False)
    reference, off = _episode_steps(env_id, 3, config, actions, mode)
    assert on and not off
    assert (np.unique(compiled[-15]).size > 1) == partial  # rows at different clocks at the end
    assert len(compiled) == len(reference)
    for a, b in zip(compiled, reference, strict=True):
        np.testing.assert_array_equal(a, b)
