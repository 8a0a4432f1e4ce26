"""The four-rooms reproduction: end to end in quick mode, figures on synthetic data, the report."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from safeoc.cli import main
from safeoc.envs import FourRoomsEnv
from safeoc.experiments.fourrooms import FourRoomsSettings, claim_tests
from safeoc.experiments.report import render_report
from safeoc.plotting.curves import moving_average, save_learning_curves
from safeoc.plotting.grid import colour_scale, save_trajectories, save_value_maps

FIGURES = (
    "fig1_environment.png",
    "fig2_return.png",
    "fig2_td_error.png",
    "fig3_trajectories.png",
    "fig4_variance.png",
    "fig4_variance_shared_scale.png",
)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("repro") / "fourrooms"
    assert main(["reproduce", "fourrooms", "--quick", "--out", str(out)]) == 0
    return out


def test_quick_reproduction_writes_everything(quick_run: Path) -> None:
    for name in (*FIGURES, "report.md", "summary.json"):
        assert (quick_run / name).is_file(), name
    sizes = {name: mpimg.imread(quick_run / name).shape for name in FIGURES}
    assert sizes["fig1_environment.png"][:2] == (400, 400)
    assert sizes["fig2_return.png"][:2] == (400, 640)
    assert sizes["fig4_variance.png"][:2] == (750, 660)
    summary = json.loads((quick_run / "summary.json").read_text())
    assert summary["settings"]["trials"] == 6 and summary["temperature"]["chosen"] in (1.0, 0.5)
    for alg in ("option-critic", "Safe OC"):
        for metric in summary["algorithms"][alg].values():
            values = [metric.get("mean", metric.get("value")), *metric["ci95"]]
            assert np.isfinite(values).all()
    assert set(summary["claims"]) == {
        "lower_variance_exact",
        "lower_variance_mc",
        "lower_std_across_trials",
        "fewer_frozen_steps",
    }
    report = (quick_run / "report.md").read_text()
    assert "## The paper's claims" in report and "fig4_variance.png" in report
    assert not list(quick_run.parent.glob(".fourrooms.partial-*"))


def test_reproduction_refuses_to_overwrite(
    quick_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = (quick_run / "summary.json").read_bytes()
    assert main(["reproduce", "fourrooms", "--quick", "--out", str(quick_run)]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert (quick_run / "summary.json").read_bytes() == before


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--trials", "0"], "trials must be an int >= 1, got 0"),
        (["--psi", "0"], "psi of Safe OC must be > 0, got 0.0"),
        (["--policies", "10"], "eval_policies (10) exceeds trials (6)"),
        (["--rollouts", "1"], "rollouts must be >= 2, got 1"),
        (["--temperature", "-1"], "temperature must be > 0, got -1.0"),
        (["--workers", "0"], "--workers must be >= 1, got 0"),
    ],
)
def test_reproduction_bad_values(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    out = tmp_path / "out"
    assert main(["reproduce", "fourrooms", "--quick", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not out.exists()


def test_settings_defaults_are_the_paper_scale() -> None:
    s = FourRoomsSettings()
    assert (s.trials, s.psi, s.eval_policies, s.rollouts) == (50, 0.1, 25, 100)


def test_learning_curves_on_synthetic_data(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    curves = {
        "option-critic": rng.normal(10, 5, size=(8, 120)),
        "Safe OC": rng.normal(20, 1, size=(8, 120)),
    }
    path = save_learning_curves(tmp_path / "c.png", curves, "return", window=10)
    assert mpimg.imread(path).shape[:2] == (400, 640)
    x = np.arange(10.0)
    np.testing.assert_allclose(moving_average(x, 3), [0, 0.5, 1, 2, 3, 4, 5, 6, 7, 8])


def test_grid_figures_on_synthetic_data(tmp_path: Path) -> None:
    env = FourRoomsEnv()
    values = np.linspace(0, 1, 104)
    values[env.goal_state] = np.nan
    maps = {"a": values, "b": 10 * values, "c": values, "d": 10 * values}
    per_column = mpimg.imread(
        save_value_maps(
            tmp_path / "v.png", env.grid, maps, "v", env.goal_state, ncols=2, shared_scale=False
        )
    )
    shared = mpimg.imread(
        save_value_maps(tmp_path / "s.png", env.grid, maps, "v", env.goal_state, ncols=2)
    )
    assert per_column.shape[:2] == (750, 660) and shared.shape[:2] == (750, 660)
    # On one scale per column, column b (values x 10) looks like column a: the two halves of
    # the image are alike; on the shared scale column a is nearly white.
    half = per_column.shape[1] // 2
    left, right = per_column[60:650, :half, :3], per_column[60:650, half : 2 * half, :3]
    s_left, s_right = shared[60:650, :half, :3], shared[60:650, half : 2 * half, :3]
    assert np.abs(left - right).mean() < 0.5 * np.abs(s_left - s_right).mean()
    states = np.array(
        [env.grid.state_of((1, 1)), env.grid.state_of((1, 2)), env.grid.state_of((2, 2))]
    )
    path = save_trajectories(
        tmp_path / "t.png",
        env.grid,
        env.goal_state,
        {"x": [(states, np.array([0, 1]))]},
        n_options=2,
    )
    assert mpimg.imread(path).shape[2] in (3, 4)


def test_a_value_map_with_negative_values_is_drawn_on_a_scale_around_zero(
    tmp_path: Path,
) -> None:
    nan = np.nan
    assert colour_scale([np.array([0.0, 2.0, nan])]) == (0.0, 2.0, "Reds")
    assert colour_scale([np.array([0.0, nan]), np.array([0.0])]) == (0.0, 1.0, "Reds")
    assert colour_scale([np.array([1.0, nan]), np.array([-3.0])]) == (-3.0, 3.0, "RdBu_r")
    env = FourRoomsEnv()
    values = np.linspace(-1, 0.5, 104)  # two thirds of the cells below zero
    image = mpimg.imread(save_value_maps(tmp_path / "m.png", env.grid, {"mean": values}, "m"))
    r, b = image[..., 0], image[..., 2]
    blue = (b > r + 0.2).mean()
    assert blue > 0.1, blue  # on [0, max] in reds they would be drawn white, not blue


def fixed_summary() -> dict:
    metric = {"mean": 1.0, "ci95": [0.5, 1.5], "n": 5}
    per_alg = {
        key: dict(metric)
        for key in (
            "final_return",
            "final_discounted_return",
            "frozen_share",
            "mean_return_exact",
            "variance_mc",
            "variance_exact",
            "variance_exact_all",
        )
    }
    per_alg["return_std_across_trials"] = {"value": 2.0, "ci95": [1.0, 3.0]}
    rng = np.random.default_rng(1)
    arrays = {
        "option-critic": {
            k: rng.normal(10, 1, 20) for k in ("variance_exact", "variance_mc", "frozen_share")
        },
        "Safe OC": {
            k: rng.normal(5, 1, 20) for k in ("variance_exact", "variance_mc", "frozen_share")
        },
    }
    arrays["option-critic"]["final_return"] = rng.normal(30, 8, 20)
    arrays["Safe OC"]["final_return"] = rng.normal(30, 1, 20)
    settings = {**FourRoomsSettings.quick().__dict__, "final_window": 30}
    cfg = {
        "gamma": 0.99,
        "alpha_q": 0.15,
        "alpha_sigma": 0.05,
        "alpha_theta": 1e-3,
        "alpha_nu": 5e-3,
        "alpha_kappa": 5e-4,
        "n_options": 4,
        "bootstrap": "greedy",
    }
    return {
        "safeoc_version": "0.0.0",
        "env": "safeoc/FrozenFourRooms-v0",
        "settings": settings,
        "algorithm_configs": {"option-critic": cfg, "Safe OC": cfg},
        "temperature": {
            "chosen": 0.5,
            "chosen_by_sweep": True,
            "rule": "a rule",
            "sweep": [
                {
                    "temperature": 0.5,
                    "algorithm": "option-critic",
                    "psi": 0.0,
                    "discounted_return": 3.0,
                    "return": 4.0,
                    "return_std_across_trials": 1.0,
                    "frozen_share": 0.5,
                }
            ],
        },
        "algorithms": {"option-critic": per_alg, "Safe OC": per_alg},
        "final_episode_length": {"option-critic": 100.0, "Safe OC": 50.0},
        "claims": claim_tests(arrays, 500, 0),
        "wall_time_s": {"training": 1.5, "statistics": 0.25},
    }


def test_report_generator_on_a_fixed_summary() -> None:
    summary = fixed_summary()
    claims = summary["claims"]
    assert claims["lower_variance_exact"]["reproduced"]
    assert claims["lower_std_across_trials"]["reproduced"]
    report = render_report(summary)
    assert "All claims reproduce with these settings." in report
    assert "| total | 1.8 |" in report and "T = 0.5" in report
    assert "| final return (undiscounted) | 1 [0.5, 1.5] | 1 [0.5, 1.5] |" in report
    summary["claims"]["lower_std_across_trials"]["reproduced"] = False
    assert "Not every claim reproduces" in render_report(summary)


def test_claim_tests_detect_no_effect() -> None:
    rng = np.random.default_rng(2)
    same = {
        k: rng.normal(10, 1, 20)
        for k in ("variance_exact", "variance_mc", "frozen_share", "final_return")
    }
    claims = claim_tests({"option-critic": same, "Safe OC": same}, 500, 0)
    assert not any(c["reproduced"] for c in claims.values())


def test_spreads_are_sample_standard_deviations() -> None:
    from safeoc.experiments.stats import sample_std, std_ratio, std_stat

    x, y = np.array([1.0, 2.0, 3.0]), np.array([2.0, 4.0, 6.0, 8.0])
    assert sample_std(x) == pytest.approx(1.0)  # sqrt(((-1)^2 + 0 + 1^2) / 2)
    assert std_stat(x) == pytest.approx(1.0)
    assert std_ratio(x, y) == pytest.approx(1.0 / np.sqrt(20.0 / 3.0))
    assert np.isnan(sample_std(np.array([5.0])))
