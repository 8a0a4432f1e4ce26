"""The MinAtar experiment (``safeoc reproduce minatar``): its sweep files, rules and report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from safeoc.cli import main
from safeoc.experiments.minatar import (
    MinatarSettings,
    choose_tuning,
    reproduce_minatar,
    stage_runs,
    stage_text,
    tuning_text,
)
from safeoc.experiments.sweeps import load_sweep

ROOT = Path(__file__).resolve().parents[1]


def names(path: Path, out: Path) -> list[str]:
    return [Path(r.folder).name for r in load_sweep(path, out).runs]


def test_the_committed_tuning_file_is_the_commands_stage_0(tmp_path: Path) -> None:
    generated = tmp_path / "tuning.toml"
    generated.write_text(tuning_text(MinatarSettings()))
    committed = ROOT / "examples" / "sweeps" / "minatar_tuning.toml"
    assert names(committed, tmp_path) == names(generated, tmp_path)
    assert len(names(committed, tmp_path)) == 3 * 2 * 2


def test_the_stages_hold_the_planned_runs(tmp_path: Path) -> None:
    # Stage 1: PPOC and 5 psi on seeds 0-2 of Breakout (18 runs). Stage 2 adds PPO on 5 seeds of
    # each game, PPOC and Safe-PPOC on the seeds they lack: 15 + 12 + 12 = 39 (the plan's table).
    s = MinatarSettings()
    stage1 = tmp_path / "s1.toml"
    stage1.write_text(stage_text(s, (3e-4, 0.01), None))
    assert len(load_sweep(stage1, tmp_path).runs) == 18
    stage2 = tmp_path / "s2.toml"
    stage2.write_text(stage_text(s, (3e-4, 0.01), 0.2))
    runs = load_sweep(stage2, tmp_path).runs
    assert len(runs) == 18 + 39
    config = runs[-1].config
    assert config["network"] == "cnn" and config["variance_target"] == "deviation"
    assert (config["num_envs"], config["n_steps"], config["n_epochs"]) == (8, 128, 3)
    assert (config["learning_rate"], config["ent_coef"], config["total_steps"]) == (
        3e-4,
        0.01,
        2_000_000,
    )
    ppo = [r for r in runs if r.config["n_options"] == 1]
    assert len(ppo) == 15 and {r.config["psi"] for r in ppo} == {0.0}
    # A psi* outside the grid (the grid's smallest when none reaches the bar is inside it) would
    # need all 5 seeds of the sweep game too.
    outside = stage_runs(s, 0.3)
    assert {tuple(r["seeds"]) for r in outside if r["psi"] == 0.3} == {(0, 1, 2, 3, 4)}


def tuning_row(lr: float, ent: float, seed: int, value: float) -> dict[str, float]:
    return {"learning_rate": lr, "ent_coef": ent, "seed": seed, "final_return": value}


def test_the_tuning_rule_takes_the_best_mean_and_breaks_ties_towards_pgx() -> None:
    s = MinatarSettings()
    rows = [
        tuning_row(lr, ent, seed, 10.0)
        for lr in s.learning_rates
        for ent in s.ent_coefs
        for seed in range(2)
    ]
    assert choose_tuning(rows, s)["learning_rate"] == 3e-4  # all tied: Pgx's pair
    assert choose_tuning(rows, s)["ent_coef"] == 0.01
    rows[0] = tuning_row(1e-4, 0.003, 0, 30.0)  # mean 20 for (1e-4, 0.003)
    assert (choose_tuning(rows, s)["learning_rate"], choose_tuning(rows, s)["ent_coef"]) == (
        1e-4,
        0.003,
    )
    with pytest.raises(ValueError, match="the tuning is not finished"):
        choose_tuning(rows[1:], s)


SMALL = MinatarSettings(
    games=("MinAtar/Breakout-v1", "MinAtar/Asterix-v1"),
    psi_grid=(0.5, 1.0),
    seeds=3,
    sweep_seeds=2,
    steps=4096,
    learning_rates=(1e-3,),
    ent_coefs=(0.01,),
    tuning_seeds=1,
)


def write_run(
    runs: Path, game: str, options: int, psi: float, seed: int, level: float, spread: float
) -> None:
    """A finished run as the sweep leaves it: config, result, progress, evaluation."""
    folder = runs / f"{game.split('/')[-1]}_o{options}_psi={psi}_seed={seed}"
    folder.mkdir(parents=True)
    config = {"env": game, "psi": psi, "n_options": options, "seed": seed}
    config |= {"variance_target": "deviation", "learning_rate": 1e-3, "ent_coef": 0.01}
    (folder / "config.json").write_text(json.dumps(config))
    (folder / "result.json").write_text(json.dumps(config))
    rows = ["update,global_step,episodic_return"]
    rows += [f"{k + 1},{1024 * (k + 1)},{level + (k % 3)}" for k in range(60)]
    (folder / "progress.csv").write_text("\n".join(rows) + "\n")
    (folder / "eval").mkdir()
    stochastic = {"mean_return": level, "std_return": spread, "cvar_10": level - 2 * spread}
    (folder / "eval" / "evaluation.json").write_text(json.dumps({"stochastic": stochastic}))


def test_the_report_applies_the_stated_rules(tmp_path: Path) -> None:
    # PPOC ~40 with spread 10; Safe-PPOC at psi 1.0 keeps 95% of the return with half the
    # spread (psi* = 1.0, its claims hold), at 0.5 it is PPOC's; PPO is reported beside them.
    out = tmp_path / "minatar"
    write_run(out / "tuning", "MinAtar/Breakout-v1", 2, 0.0, 0, 40.0, 10.0)
    for game in SMALL.games:
        for seed in range(3):
            write_run(out / "runs", game, 2, 0.0, seed, 40.0 + seed, 10.0 + seed)
            write_run(out / "runs", game, 2, 1.0, seed, 38.0 + seed, 5.0 + seed)
            write_run(out / "runs", game, 1, 0.0, seed, 30.0 + seed, 12.0)
            if game == SMALL.sweep_game and seed < 2:
                write_run(out / "runs", game, 2, 0.5, seed, 40.0, 10.0)
    summary = reproduce_minatar(out, SMALL, report_only=True)
    assert summary["tuning"]["learning_rate"] == 1e-3
    assert summary["psi_rule"]["targets"]["deviation"]["psi_star"] == 1.0
    breakout = summary["games"]["MinAtar/Breakout-v1"]
    assert set(breakout["arms"]) == {"PPO", "PPOC", "Safe-PPOC"}
    assert breakout["arms"]["PPO"]["final_return"]["mean"] == pytest.approx(32.0, abs=0.1)
    assert breakout["arms"]["PPOC"]["final_return"]["seed_std"] == pytest.approx(1.0)
    claims = breakout["claims"]
    assert claims["std_ratio"] == pytest.approx(6.0 / 11.0)
    assert claims["cvar_difference"] == pytest.approx((39 - 12) - (41 - 22))
    assert claims["verdicts"] == {"higher CVaR_10%": "holds", "lower per-episode std": "holds"}
    report = (out / "report.md").read_text()
    assert "**Runs finished: 21 of 21**" in report and "**psi* = 1.0**" in report
    assert "Chosen: learning rate **0.001**" in report and "](risk_return.png)" in report
    files = ("report.md", "summary.json", "risk_return.png", "curves_breakout_v1.png")
    before = {f: (out / f).read_bytes() for f in files}
    assert main(["reproduce", "minatar", "--out", str(out), "--report-only", "--seeds", "3"]) == 0
    # The command's defaults are the full experiment (other settings): it reports on the same
    # runs, and the small settings' report is rebuilt byte for byte.
    reproduce_minatar(out, SMALL, report_only=True)
    assert before == {f: (out / f).read_bytes() for f in files}


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"tuning_seeds": 0}, "tuning_seeds must be >= 1"),
        ({"learning_rates": ()}, "learning_rates must hold positive numbers"),
        ({"ent_coefs": (-0.1,)}, "ent_coefs must hold positive numbers"),
        ({"sweep_game": "MinAtar/Freeway-v1"}, "the sweep task 'MinAtar/Freeway-v1' must be"),
        ({"psi_grid": (0.0,)}, "psi_grid must hold psi > 0 only"),
    ],
)
def test_bad_settings_are_refused(kw: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        MinatarSettings(**kw)  # type: ignore[arg-type]


def test_report_only_without_runs_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["reproduce", "minatar", "--out", str(tmp_path / "none"), "--report-only"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds no runs to report on" in err[0]


def test_two_runs_of_one_setting_are_refused_but_ppo_beside_ppoc_is_not(tmp_path: Path) -> None:
    import shutil

    from safeoc.experiments.minatar import read_runs

    runs = tmp_path / "runs"
    write_run(runs, "MinAtar/Breakout-v1", 1, 0.0, 0, 30.0, 12.0)
    write_run(runs, "MinAtar/Breakout-v1", 2, 0.0, 0, 40.0, 10.0)
    assert sorted(r.n_options for r in read_runs(runs)) == [1, 2]
    shutil.copytree(runs / "Breakout-v1_o2_psi=0.0_seed=0", runs / "again")
    with pytest.raises(ValueError, match=r"two runs of MinAtar/Breakout-v1 options 2 psi 0\.0"):
        read_runs(runs)
