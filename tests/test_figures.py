"""The figure module: every paper figure renders to PNG and PDF, labelled; the GIF animates."""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest
from PIL import Image

import cegt
import cegt.policies.available  # noqa: F401  (registers the built-in policies)
from cegt.policies import REGISTRY
from cegt.viz import FIGURES, animate, render_all, save_figure, style

# Its module fixtures are built on one xdist worker only (`--dist loadgroup`, pyproject.toml).
pytestmark = pytest.mark.xdist_group("test_figures")

EXPECTED = [
    "fig05_lane_change", "fig06_case1_run", "fig07_case1_causal", "fig08_case1_reward_cegt_egt",
    "fig09_case1_collisions", "fig10_case1_ttc_all", "fig11_case1_ttc_av1_av2",
    "fig12_case1_ttc_av3_av4", "fig13_case1_reward", "fig14_case1_speed", "fig15_case2_run",
    "fig16_case2_causal", "fig17_case2_collisions", "fig18_case2_reward",
    "fig19_case2_speed_p100", "fig20_case2_speed_p200", "fig21_case2_speed_p300",
]
RUNS, DURATION = 12, 3.0


@pytest.fixture(scope="module")
def data():
    policies = ",".join(REGISTRY)
    out = {
        # a short, certain lane change of AV 3 so Fig. 5 shows a whole manoeuvre in 3 s
        "lane_change": cegt.simulate("case2", policies="cegt", runs=1, seed=0, duration=DURATION,
                                     overrides=["lane_change.duration=2",
                                                "lane_change.probability=1"]),
        "case1": cegt.simulate("case1", policies=policies, runs=RUNS, seed=0, duration=DURATION),
    }
    for penalty in (100, 200, 300):
        out[f"case2_p{penalty}"] = cegt.simulate(
            "case2", policies=policies, runs=RUNS, seed=0, duration=DURATION,
            overrides=[f"rewards.collision_penalty=-{penalty}"])
    return out


@pytest.fixture(scope="module")
def rendered(data, tmp_path_factory):
    folder = tmp_path_factory.mktemp("figures")
    seen = []
    paths = render_all(data, folder, curve_runs=10, progress=lambda name, s: seen.append(name))
    return folder, paths, seen


def test_registry_has_exactly_the_papers_figures():
    assert list(FIGURES) == EXPECTED
    for name, spec in FIGURES.items():
        assert spec.name == name
        assert spec.caption and spec.claim and spec.paper.startswith("Fig. ")
        assert set(spec.data) <= {"lane_change", "case1", "case2_p100", "case2_p200",
                                  "case2_p300"}


def test_every_figure_written_as_png_and_pdf(rendered):
    folder, paths, seen = rendered
    assert seen == EXPECTED
    assert len(paths) == 2 * len(EXPECTED)
    for name in EXPECTED:
        png, pdf = folder / f"{name}.png", folder / f"{name}.pdf"
        assert png in paths and pdf in paths
        assert png.stat().st_size > 5_000 and pdf.stat().st_size > 2_000
        assert pdf.read_bytes()[:5] == b"%PDF-"
        with Image.open(png) as image:
            image.verify()
        with Image.open(png) as image:
            width, height = image.size
        assert 700 <= width <= 1100 and 300 <= height <= 1100, (name, image.size)


def test_every_axes_is_labelled_and_titled(data):
    for name, spec in FIGURES.items():
        fig = spec.render(data, curve_runs=10)
        axes = [ax for ax in fig.axes if ax.get_visible()]
        assert axes, name
        for ax in axes:
            assert ax.get_ylabel().strip(), (name, "y label")
            assert ax.get_title().strip() or fig.get_suptitle().strip(), (name, "title")
        # panels sharing x label only the bottom row; at least one per column carries it
        labelled = [ax for ax in axes if ax.get_xlabel().strip()]
        assert len(labelled) >= min(len(axes), 2), (name, "x labels")


def test_policies_present_are_drawn_in_their_colour(data):
    fig = FIGURES["fig13_case1_reward"].render(data)
    colours = {line.get_color() for line in fig.axes[0].get_lines()}
    for policy in REGISTRY:
        assert style.policy_color(policy) in colours


def test_a_subset_of_policies_renders(tmp_path):
    only = cegt.simulate("case1", policies="cegt", runs=3, seed=1, duration=1.0)
    data = {"case1": only}
    for name in ("fig08_case1_reward_cegt_egt", "fig09_case1_collisions", "fig10_case1_ttc_all",
                 "fig14_case1_speed"):
        paths = save_figure(FIGURES[name].render(data, curve_runs=2), tmp_path, name)
        assert all(p.stat().st_size > 0 for p in paths)


def test_missing_data_is_reported_before_drawing(tmp_path):
    with pytest.raises(KeyError, match="case2_p300"):
        render_all({}, tmp_path, names=["fig21_case2_speed_p300"])
    with pytest.raises(KeyError, match="unknown figure"):
        render_all({}, tmp_path, names=["fig99"])
    assert not any(tmp_path.iterdir())


def test_band_statistics_skip_missing_values_quietly():
    samples = np.array([[1.0, np.nan, np.inf], [3.0, np.nan, 5.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mean, sd, count = style.mean_sd(samples)
    assert mean[0] == 2.0 and np.isclose(sd[0], np.sqrt(2.0))
    assert np.isnan(mean[1]) and np.isnan(sd[1]) and count[1] == 0
    assert mean[2] == 5.0 and sd[2] == 0.0


def test_animation_writes_a_multi_frame_gif(data, tmp_path):
    path = animate(data["lane_change"], 0, "cegt", tmp_path / "run.gif", fps=10)
    with Image.open(path) as gif:
        assert gif.format == "GIF"
        assert gif.n_frames == int(round(DURATION / 0.1)) + 1
        assert gif.size[0] >= 600


def test_animation_rejects_unknown_run_or_policy(data, tmp_path):
    with pytest.raises(ValueError, match="policy 'nope'"):
        animate(data["lane_change"], 0, "nope", tmp_path / "x.gif")
    with pytest.raises(ValueError, match="run 7"):
        animate(data["lane_change"], 7, "cegt", tmp_path / "x.gif")
    assert not (tmp_path / "x.gif").exists()


def test_viz_has_no_import_side_effects_and_core_never_imports_it():
    code = (
        "import sys, matplotlib\n"
        # copy() does not resolve the automatic backend (reading rcParams['backend'] would)
        "before = matplotlib.rcParams.copy()\n"
        "import cegt, cegt.policies.available\n"
        "cegt.simulate('case1', policies='cegt', runs=1, duration=0.2)\n"
        "assert 'cegt.viz' not in sys.modules, 'core imported viz'\n"
        "import cegt.viz\n"
        "assert 'matplotlib.pyplot' not in sys.modules, 'viz imported pyplot'\n"
        "after = matplotlib.rcParams.copy()\n"
        "changed = [k for k in after if k != 'backend' and after[k] != before[k]]\n"
        "assert not changed, f'viz changed rcParams {changed}'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ---------------------------------------------------------------- the data a figure plots
# Each expectation is computed here from the results tables with pandas, independently of the
# figure code, and compared with what the figure's artists hold before saving.

CURVE_RUNS = 10


def _first_runs(results, policy):
    tr = results.trajectories
    return tr[(tr.policy.astype(str) == policy) & (tr.run < CURVE_RUNS)]


def _lines(ax) -> dict[str, np.ndarray]:
    """Each labelled line of `ax` by label: its y data."""
    return {line.get_label(): np.asarray(line.get_ydata(), dtype=float)
            for line in ax.get_lines() if not line.get_label().startswith("_")}


def _label_of(lines: dict, policy: str) -> np.ndarray:
    name = style.policy_label(policy)
    found = [y for label, y in lines.items() if label == name or label.startswith(name + " (")]
    assert len(found) == 1, (policy, list(lines))
    return found[0]


def test_speed_panels_plot_each_avs_mean_speed_over_the_first_runs(data):
    """Fig. 14: in the panel of AV k, the line of a policy is AV k's speed averaged over runs."""
    results = data["case1"]
    fig = FIGURES["fig14_case1_speed"].render(data, curve_runs=CURVE_RUNS)
    panels = {ax.get_title(): ax for ax in fig.axes if ax.get_visible()}
    assert set(panels) == {f"AV {k}" for k in (1, 2, 3, 4)}
    for title, ax in panels.items():
        lines = _lines(ax)
        vehicle = int(title.split()[1])
        for policy in REGISTRY:
            rows = _first_runs(results, policy)
            expected = rows[rows.vehicle == vehicle].groupby("step").v.mean().to_numpy()
            np.testing.assert_allclose(_label_of(lines, policy), expected, rtol=1e-12)


def test_reward_curves_plot_the_summed_cumulative_reward_and_label_its_final_mean(data):
    """Fig. 13: per policy, the sum over AVs of the cumulative reward, averaged over runs; the
    legend quotes the final value."""
    results = data["case1"]
    fig = FIGURES["fig13_case1_reward"].render(data, curve_runs=CURVE_RUNS)
    lines = _lines(fig.axes[0])
    for policy in REGISTRY:
        per_run = _first_runs(results, policy).groupby(["run", "step"]).cum_reward.sum()
        expected = per_run.unstack("step").mean(axis=0).to_numpy()
        np.testing.assert_allclose(_label_of(lines, policy), expected, rtol=1e-12)
        label = next(k for k in lines if k.startswith(style.policy_label(policy) + " ("))
        assert f"mean {expected[-1]:,.0f} at t = " in label


def test_ttc_curves_average_the_clipped_signed_ttc_over_avs_then_runs(data):
    """Fig. 10: mean over AVs with a leader of the signed TTC clipped to +-100 s, then over runs."""
    results = data["case1"]
    fig = FIGURES["fig10_case1_ttc_all"].render(data, curve_runs=CURVE_RUNS)
    lines = _lines(fig.axes[0])
    for policy in REGISTRY:
        rows = _first_runs(results, policy).assign(
            clipped=lambda f: f.ttc_signed.clip(-100.0, 100.0))
        per_run = rows.groupby(["run", "step"]).clipped.mean().unstack("step")
        expected = per_run.mean(axis=0, skipna=True).to_numpy()
        np.testing.assert_allclose(_label_of(lines, policy), expected, rtol=1e-12,
                                   equal_nan=True)


def test_collision_figure_plots_every_runs_count_and_the_mean(data):
    """Fig. 17: one dot per run at its collision count, and the mean written above each policy."""
    results = data["case2_p100"]
    fig = FIGURES["fig17_case2_collisions"].render(data, curve_runs=CURVE_RUNS)
    ax = fig.axes[0]
    names = [t.get_text() for t in ax.get_xticklabels()]
    runs = results.runs.assign(policy=results.runs.policy.astype(str))
    dots = [c for c in ax.collections if len(c.get_offsets()) == RUNS]
    means = [t.get_text() for t in ax.texts]
    for pos, policy in enumerate(style.ordered_policies(REGISTRY)):
        assert names[pos] == style.policy_label(policy)
        counts = runs[runs.policy == policy].collisions.to_numpy(float)
        mine = [c for c in dots if np.all(np.abs(c.get_offsets()[:, 0] - pos) < 0.2)]
        assert len(mine) == 1, policy
        assert sorted(mine[0].get_offsets()[:, 1]) == sorted(counts)
        assert means[pos] == f"mean {counts.mean():.2f}"


def test_causal_figure_plots_one_cegt_run_per_av(data):
    """Fig. 7: each AV's causal influence C_i(t) of CEGT's run 0, step by step."""
    results = data["case1"]
    fig = FIGURES["fig07_case1_causal"].render(data, curve_runs=CURVE_RUNS)
    lines = _lines(fig.axes[0])
    run0 = _first_runs(results, "cegt").query("run == 0")
    for vehicle, rows in run0.groupby("vehicle"):
        np.testing.assert_array_equal(lines[f"AV {vehicle}"],
                                      rows.sort_values("step").causal_influence.to_numpy())
