"""The PettingZoo ParallelEnv (cegt.envs.multi): API and seed tests, removal of ended agents."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pettingzoo")
from pettingzoo.test import parallel_api_test, parallel_seed_test  # noqa: E402

from cegt.envs import EnvError  # noqa: E402
from cegt.envs.multi import parallel_env  # noqa: E402
from cegt.envs.observe import FASTER  # noqa: E402

SMALL = {"vehicles_count": 6, "duration": 5.0, "simulation_frequency": 5}


def test_parallel_api_every_vehicle():
    env = parallel_env("cegt/Highway-v0", config=SMALL)
    assert env.possible_agents == [f"av_{k}" for k in range(1, 8)]
    parallel_api_test(env, num_cycles=20)


def test_parallel_api_chosen_agents_continuous():
    env = parallel_env("cegt/Case2-v0", agents=[1, 3],
                       config={"action": {"type": "ContinuousAction"}, "duration": 3.0})
    assert env.possible_agents == ["av_1", "av_3"]
    parallel_api_test(env, num_cycles=10)


def test_parallel_seed():
    parallel_seed_test(lambda: parallel_env("cegt/Highway-v0", config=SMALL))


def test_ended_agents_are_removed_and_handed_to_traffic():
    env = parallel_env("cegt/Case1-v0", agents=[2, 4], config={"traffic": "idm"})
    env.reset(seed=0)
    world = env.core.world
    assert (world.codes[0, [1, 3]] == 0).all()  # the agents' vehicles: the outside driver
    crashes = 0
    while env.agents:
        live = list(env.agents)
        _, rewards, terminations, truncations, _ = env.step({a: FASTER for a in env.agents})
        assert set(rewards) == set(live)
        for agent in live:
            ended = terminations[agent] or truncations[agent]
            assert (agent in env.agents) != ended
            if terminations[agent]:
                crashes += 1
                assert world.codes[0, int(agent[3:]) - 1] == 1  # now the traffic's driver
    assert crashes > 0  # full speed into the platoon ends in collisions
    env.reset(seed=0)
    assert env.agents == ["av_2", "av_4"] and (world.codes[0, [1, 3]] == 0).all()


def test_multi_agent_bad_input():
    with pytest.raises(EnvError, match="agents = \\[0\\]: must be 'all' or a non-empty list"):
        parallel_env("cegt/Case1-v0", agents=[0])
    with pytest.raises(EnvError, match="env_id = 'cegt/Nope-v0': unknown"):
        parallel_env("cegt/Nope-v0")
    env = parallel_env("cegt/Case1-v0", agents=[1, 2])
    env.reset(seed=0)
    with pytest.raises(EnvError, match="no action for av_2"):
        env.step({"av_1": 1})
    with pytest.raises(EnvError, match="agent 'av_9': unknown"):
        env.step({"av_1": 1, "av_2": 1, "av_9": 1})
    with pytest.raises(EnvError, match="out of range"):
        env.step({"av_1": 7, "av_2": 1})


def test_agents_see_the_same_world():
    """An agent's own row is its vehicle: the two agents' ego rows are those vehicles' states."""
    env = parallel_env("cegt/Highway-v0", agents=[2, 5],
                       config={**SMALL, "observation": {"type": "Kinematics",
                                                        "normalize": False}})
    obs, _ = env.reset(seed=3)
    state = env.core.world.state
    for agent, vehicle in (("av_2", 1), ("av_5", 4)):
        np.testing.assert_allclose(obs[agent][0, [1, 3]], [state.x[0, vehicle],
                                                           state.v[0, vehicle]], rtol=1e-6)


def test_compiled_multi_agent_env_equals_the_numpy_env(monkeypatch):
    """Agents removed and handed to the traffic (the compiled loop rebound mid-episode) give the
    numpy step's bits."""
    from cegt import fused

    def episode():
        env = parallel_env("cegt/Case1-v0", agents=[2, 4], config={"traffic": "cegt"})
        obs, _ = env.reset(seed=0)
        out, ended = [obs["av_2"]], 0
        while env.agents:
            obs, rewards, terminations, _, _ = env.step({a: FASTER for a in env.agents})
            out += [np.array([rewards.get(a, np.nan) for a in ("av_2", "av_4")])]
            out += [obs[a] for a in sorted(obs)]
            ended += sum(terminations.values())
        state = env.core.world.state
        return out + [state.x, state.v, state.cum_reward, env.core.world.codes], ended

    compiled, ended = episode()
    monkeypatch.setattr(fused, "supports", lambda *args: False)
    reference, _ = episode()
    assert ended > 0  # an agent was removed (its vehicle handed to the traffic)
    assert len(compiled) == len(reference)
    for a, b in zip(compiled, reference, strict=True):
        np.testing.assert_array_equal(a, b)
