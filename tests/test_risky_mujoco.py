"""The risky MuJoCo experiment (``safeoc reproduce risky-mujoco``): its sweeps and psi rule."""

from __future__ import annotations

from pathlib import Path

import pytest

from safeoc.experiments.risky_mujoco import (
    PPOC_TARGET,
    RiskySettings,
    choose_psis,
    stage_runs,
    sweep_text,
)
from safeoc.experiments.sweeps import load_sweep

ROOT = Path(__file__).resolve().parents[1]


def names(path: Path, out: Path) -> list[str]:
    return [Path(r.folder).name for r in load_sweep(path, out).runs]


def test_the_committed_stage1_file_is_the_commands_stage1(tmp_path: Path) -> None:
    generated = tmp_path / "stage1.toml"
    generated.write_text(sweep_text(RiskySettings(), None))
    committed_file = ROOT / "examples" / "sweeps" / "risky_stage1.toml"
    committed = names(committed_file, tmp_path)
    assert committed == names(generated, tmp_path)
    # PPOC on 10 seeds of both tasks; 5 psi x 2 targets x 3 seeds of the sweep task.
    assert len(committed) == 2 * 10 + 5 * 2 * 3
    assert load_sweep(committed_file, tmp_path).runs[0].eval_episodes == 100


def test_stage2_adds_each_targets_psi_star_on_every_seed_of_every_task(tmp_path: Path) -> None:
    s = RiskySettings()
    stage1 = {tuple(sorted(r.items(), key=str)) for r in map(str_items, stage_runs(s, None))}
    stage2 = stage_runs(s, {"td": 0.2, "deviation": 0.7})
    added = [r for r in stage2 if tuple(sorted(str_items(r).items(), key=str)) not in stage1]
    seeds = {(r["env"], r["variance_target"]): r["seeds"] for r in added}
    # td's 0.2 is a psi of the sweep: RiskyHopper seeds 0-2 are the sweep's own runs.
    assert seeds == {
        ("safeoc/RiskyHopper-v0", "td"): list(range(3, 10)),
        ("safeoc/RiskyHalfCheetah-v0", "td"): list(range(10)),
        ("safeoc/RiskyHopper-v0", "deviation"): list(range(10)),
        ("safeoc/RiskyHalfCheetah-v0", "deviation"): list(range(10)),
    }
    assert {r["psi"] for r in added if r["variance_target"] == "td"} == {0.2}
    path = tmp_path / "stage2.toml"
    path.write_text(sweep_text(s, {"td": 0.2, "deviation": 0.7}))
    assert len(load_sweep(path, tmp_path).runs) == 50 + 7 + 10 + 10 + 10


def str_items(run: dict[str, object]) -> dict[str, str]:
    return {k: str(v) for k, v in run.items()}


def rows(means: dict[tuple[str, float], list[float]]) -> list[dict[str, object]]:
    return [
        {
            "env": "safeoc/RiskyHopper-v0",
            "psi": psi,
            "variance_target": target,
            "seed": seed,
            "final_return": value,
        }
        for (target, psi), values in means.items()
        for seed, value in enumerate(values)
    ]


def test_psi_star_is_the_largest_psi_within_the_bar_for_each_target() -> None:
    s = RiskySettings(psi_grid=(0.1, 0.5, 1.0))
    table = {
        (PPOC_TARGET, 0.0): [100.0, 100.0, 100.0],
        ("td", 0.1): [95.0, 95.0, 95.0],
        ("td", 0.5): [80.0, 100.0, 90.0],  # mean 90: at the bar
        ("td", 1.0): [50.0, 50.0, 50.0],
        ("deviation", 0.1): [89.0, 89.0, 89.0],
        ("deviation", 0.5): [10.0, 10.0, 10.0],
        ("deviation", 1.0): [89.9, 89.9, 89.9],
    }
    rule = choose_psis(rows(table), s)
    assert rule["bar"] == pytest.approx(90.0)
    assert rule["targets"]["td"]["psi_star"] == 0.5
    assert not rule["targets"]["td"]["no_psi_within_bar"]
    # No psi of deviation reaches the bar: the smallest psi, flagged.
    assert rule["targets"]["deviation"] == {
        "psi_star": 0.1,
        "mean_final_return_by_psi": {"0.1": 89.0, "0.5": 10.0, "1.0": pytest.approx(89.9)},
        "no_psi_within_bar": True,
    }
    # A missing seed stops the rule with a line saying which.
    del table["td", 1.0][2]
    with pytest.raises(ValueError, match=r"td psi 1\.0 has 2 of 3 runs"):
        choose_psis(rows(table), s)


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"targets": ("moment",)}, "targets must be some of"),
        ({"psi_grid": (0.0, 0.1)}, "psi_grid must hold psi > 0 only"),
        ({"sweep_seeds": 11}, "sweep_seeds 11 is more than seeds 10"),
        ({"sweep_env": "Hopper-v5"}, "the sweep task 'Hopper-v5' must be one of"),
    ],
)
def test_bad_settings_are_refused(kw: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        RiskySettings(**kw)  # type: ignore[arg-type]
