"""Learn to drive among CEGT traffic with the cross-entropy method: numpy only, one vector env.

    PYTHONPATH=src python examples/cem_highway.py --out out/cem [--iterations 12] [--population 32]

The agent is a linear policy over the flattened Kinematics observation: action = argmax(W obs + b)
among the five meta-actions. The cross-entropy method (Rubinstein 1999; Szita and Lorincz 2006 used
it for Tetris) keeps a Gaussian over the weights: each iteration draws `population` policies,
scores each on `episodes` episodes, and refits the mean and spread to the best `elite` share.
Every policy x episode is one env of a single vector env (`gym.make_vec`, vector_entry_point),
so an iteration is one batch of episodes: env p * episodes + e runs policy p.

Beside the learning curve (mean and best return of each iteration's population) the figure shows
the returns of the traffic's own drivers driving the ego on the same episodes (`ego_driver`:
cegt, egt, nash, stackelberg, idm) and of always-IDLE. Writes cem.png and cem.json to --out.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import numpy as np

import cegt.envs  # noqa: F401  (registers cegt/Highway-v0)

DRIVERS = ("cegt", "egt", "nash", "stackelberg", "idm")


def returns(config: dict, envs: int, act, seed: int) -> np.ndarray:
    """The return of every env's first episode; act(obs) -> actions (envs,)."""
    env = gym.make_vec("cegt/Highway-v0", num_envs=envs, vectorization_mode="vector_entry_point",
                       config=config, autoreset_mode="Disabled")
    obs, _ = env.reset(seed=seed)
    total, done = np.zeros(envs), np.zeros(envs, bool)
    while not done.all():
        obs, reward, terminated, truncated, _ = env.step(act(obs))
        total += np.where(done, 0.0, reward)
        done |= terminated | truncated
    return total


def linear_actions(weights: np.ndarray, episodes: int):
    """act(obs) for policies `weights` (population, features + 1, actions), each on `episodes`
    consecutive envs."""
    def act(obs: np.ndarray) -> np.ndarray:
        x = obs.reshape(len(obs), -1)
        w = np.repeat(weights, episodes, axis=0)
        scores = np.einsum("ef,efa->ea", x, w[:, :-1]) + w[:, -1]
        return scores.argmax(axis=1)
    return act


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/cem")
    ap.add_argument("--iterations", type=int, default=12)
    ap.add_argument("--population", type=int, default=32)
    ap.add_argument("--episodes", type=int, default=4, help="episodes per policy")
    ap.add_argument("--elite", type=float, default=0.25, help="share of policies refitted to")
    ap.add_argument("--duration", type=float, default=20.0, help="episode length (s)")
    ap.add_argument("--traffic", default="cegt")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    config = {"traffic": args.traffic, "duration": args.duration, "simulation_frequency": 5}
    probe = gym.make("cegt/Highway-v0", config=config)
    features = int(np.prod(probe.observation_space.shape))
    actions = int(probe.action_space.n)
    rng = np.random.default_rng(args.seed)
    mean = np.zeros((features + 1, actions))
    sd = np.ones_like(mean)
    n_elite = max(1, int(round(args.elite * args.population)))
    envs = args.population * args.episodes
    curve = []
    for iteration in range(args.iterations):
        weights = mean + sd * rng.standard_normal((args.population, *mean.shape))
        # Fresh episodes each iteration (seed + iteration), the same for every policy of it.
        scores = returns(config, envs, linear_actions(weights, args.episodes),
                         args.seed + iteration).reshape(args.population, args.episodes).mean(1)
        elite = weights[np.argsort(scores)[-n_elite:]]
        mean, sd = elite.mean(axis=0), elite.std(axis=0) + 0.05  # a floor keeps it exploring
        curve.append({"iteration": iteration, "mean": float(scores.mean()),
                      "best": float(scores.max())})
        print(json.dumps(curve[-1]), flush=True)
    # The learned mean policy and the baselines on the same held-out episodes.
    test_seed, test_envs = args.seed + 10_000, max(args.episodes * 4, 8)
    learned = returns(config, test_envs, linear_actions(mean[None], test_envs), test_seed)
    baselines = {"idle": returns(config, test_envs, lambda o: np.ones(len(o), int), test_seed)}
    for driver in DRIVERS:
        baselines[driver] = returns({**config, "ego_driver": driver}, test_envs,
                                    lambda o: np.ones(len(o), int), test_seed)
    result = {"curve": curve, "learned": float(learned.mean()),
              "baselines": {k: float(v.mean()) for k, v in baselines.items()},
              "config": config, "population": args.population, "episodes": args.episodes}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "cem.json").write_text(json.dumps(result, indent=1))
    plot(result, out / "cem.png")
    print(json.dumps({"learned": result["learned"], **result["baselines"]}))
    return result


def plot(result: dict, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from cegt.viz import style

    fig = Figure(figsize=(7, 4), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    it = [c["iteration"] for c in result["curve"]]
    ax.plot(it, [c["mean"] for c in result["curve"]], "o-", color="black",
            label="CEM: population mean")
    ax.plot(it, [c["best"] for c in result["curve"]], "s--", color="black", alpha=0.5,
            label="CEM: best policy")
    ax.axhline(result["learned"], color="black", linewidth=2.5, alpha=0.3,
               label="CEM: final mean policy (held-out episodes)")
    for name, value in result["baselines"].items():
        ax.axhline(value, color=style.policy_color(name) if name != "idle" else "#BBBBBB",
                   linestyle=":", label=f"ego driven by {style.policy_label(name)}"
                   if name != "idle" else "always IDLE")
    ax.set_xlabel("iteration")
    ax.set_ylabel("episode return (highway-env reward)")
    ax.set_title(f"Cross-entropy method on cegt/Highway-v0, {result['config']['traffic']} "
                 "traffic", fontsize=10, loc="left")
    ax.legend(fontsize=7, loc="lower right")
    style.finish_axes(ax)
    fig.savefig(path)


if __name__ == "__main__":
    main()
