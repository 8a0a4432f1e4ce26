"""`safeoc evaluate` and `safeoc theory check` end to end."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from safeoc.cli import main


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "run"
    assert (
        main(
            [
                "train",
                "tabular",
                "--trials",
                "3",
                "--episodes",
                "200",
                "--psi",
                "0.1",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    return out


def test_evaluate_exact_and_monte_carlo(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", str(run_dir), "--exact"]) == 0
    assert main(["evaluate", str(run_dir), "--monte-carlo", "200", "--horizon", "3000"]) == 0
    out = capsys.readouterr().out
    assert out.count("all") == 2
    with np.load(run_dir / "eval_exact" / "variance_map.npz", allow_pickle=False) as exact:
        assert exact["start_var"].shape == (3, 104) and str(exact["method"]) == "exact"
        ex_mean, ex_var = exact["start_mean"], exact["start_var"]
    with np.load(run_dir / "eval_mc" / "variance_map.npz", allow_pickle=False) as mc:
        starts = mc["start_states"]
        assert len(starts) == 103 and 62 not in starts
        z = (mc["start_var"][:, starts] - ex_var[:, starts]) / mc["se_var"][:, starts]
        zm = (mc["start_mean"][:, starts] - ex_mean[:, starts]) / mc["se_mean"][:, starts]
    # 309 (trial, start) pairs: the mean |z| of a correct estimator is about 0.8.
    assert np.abs(z).mean() < 1.2 and np.abs(zm).mean() < 1.2
    summary = json.loads((run_dir / "eval_mc" / "variance_map.json").read_text())
    assert summary["n_rollouts"] == 200 and len(summary["mean_variance"]) == 3
    assert np.isfinite(summary["mean_over_trials"]["mean_variance"])
    image = mpimg.imread(run_dir / "eval_exact" / "variance_map.png")
    assert image.ndim == 3 and image.shape[0] > 200


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([], "give exactly one of --exact and --monte-carlo N"),
        (["--exact", "--monte-carlo", "10"], "give exactly one"),
        (["--monte-carlo", "1"], "--monte-carlo must be >= 2, got 1"),
        (["--monte-carlo", "10", "--horizon", "0"], "--horizon must be >= 1, got 0"),
    ],
)
def test_evaluate_bad_values(
    run_dir: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    assert main(["evaluate", str(run_dir), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_evaluate_refuses_a_foreign_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["evaluate", str(tmp_path), "--exact"]) == 2
    assert "not a safeoc run folder" in capsys.readouterr().err


def test_theory_check(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "theory.json"
    assert main(["theory", "check", "--partly", "5", "--trained", "30", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Theorem 1" in printed and "Gradient check" in printed
    result = json.loads(out.read_text())
    for row in result["theorem1"]:
        if row["form"] == "sampled":
            assert row["max_relative_error"] < 1e-9
        else:
            assert row["max_relative_error"] > 0.05
    for row in result["gradient"]:
        if row["psi"] == 0.0 and row["policy"] != "random":
            assert row["cosine"] == pytest.approx(1.0, abs=1e-9)
        if row["psi"] > 0.0 and row["group"] == "theta":
            assert row["cosine"] < 0.99  # the paper's direction is not the gradient
    assert main(["theory", "check", "--partly", "50", "--trained", "10"]) == 2
