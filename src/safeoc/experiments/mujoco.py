"""The paper's Fig. 5 at its scale: PPO, PPOC and Safe-PPOC on MuJoCo tasks over many seeds.

``safeoc reproduce mujoco --out DIR`` is two sweeps of the project's sweep runner
(``experiments/sweeps.py``, so finished runs are skipped and unfinished ones resumed, locally or
on Ray) into ``DIR/runs``, then an evaluation and a report:

1. stage 1, every run that does not depend on Safe-PPOC's psi: the psi sweep on one task
   (``psi_grid`` x ``sweep_seeds``, 2 options; psi = 0 is PPOC), PPOC on ``seeds`` seeds and
   PPO (1 option) on ``ppo_seeds`` seeds of every task;
2. psi* by the rule stated before any result (``choose_psi``): the largest psi of the sweep whose
   mean final return over its seeds is at least ``tolerance`` x PPOC's;
3. stage 2: the same runs plus Safe-PPOC with psi* on ``seeds`` seeds of every task;
4. every finished run's final policy evaluated over ``eval_episodes`` episodes
   (``RUN/eval/evaluation.json``);
5. ``DIR/report.md``, ``DIR/summary.json``, one learning-curve figure per task and the psi
   sweep's risk-return figure (``report_mujoco``), which need only each run's ``config.json``,
   ``result.json``, ``progress.csv`` and ``eval/evaluation.json``: ``--report-only`` rebuilds
   them from the committed run files.

With ``new_arm``, stages 3 and 4 add Safe-PPOC with the new variance target (its psi sweep,
then its own psi* on every task), and the Monte Carlo oracle checks seed 0 of each Safe-PPOC arm
on each task (``experiments/arm_check.py``: ``DIR/arm_checks``, quoted by the report; a run
whose checkpoint is gone is trained again into ``DIR/retrained`` first).

``DIR/provenance.json`` names the code that trained the runs (the git commit of the source
tree, written when the command starts runs; the report quotes it).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from safeoc.experiments import PRESET_COMPILER
from safeoc.experiments.arm_check import (
    RETRAINED_DIR,
    arm_check_lines,
    arm_check_rows,
    check_arms,
)
from safeoc.experiments.stats import (
    bootstrap_interval,
    iqm,
    iqm_stat,
    mean_ratio,
    mean_stat,
    sample_std,
    std_ratio,
)
from safeoc.io import made_folder, read_json, write_json, write_text
from safeoc.runs import (
    FINAL_UPDATES,
    RunFolder,
    deep_final_return,
    refuse_two_runs_of_one_setting,
)

ENVS = ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5")
PSI_GRID = (0.0, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
LAST = FINAL_UPDATES  # the window of the final return and of the within-run std
RESAMPLES = 10_000
ALGORITHMS = ("PPO", "PPOC", "Safe-PPOC")


@dataclass(frozen=True)
class Fig5Settings:
    """What Fig. 5 trains (the defaults are the paper-scale experiment)."""

    envs: tuple[str, ...] = ENVS
    sweep_env: str = "Hopper-v5"
    psi_grid: tuple[float, ...] = PSI_GRID
    seeds: int = 10
    sweep_seeds: int = 5
    ppo_seeds: int = 5
    steps: int = 1_000_000
    psi: float | None = None  # None: psi* by the rule of ``choose_psi``
    tolerance: float = 0.9
    eval_episodes: int = 20
    # Every run's variance target, written into the sweep files so that they do not follow the
    # trainer's default: Fig. 5 tests the paper's estimator (delta^2 reward, gamma^2 discount).
    variance_target: str = "td"
    # The variance target of the second Safe-PPOC arm (stages 3 and 4): the trainer's default.
    new_target: str = "deviation"
    new_arm: bool = False  # train that arm too (stages 3 and 4), then check both arms' critics
    check_states: int = 30  # the oracle on seed 0 of each arm: states x roll-outs per state
    check_rollouts: int = 50
    extra: dict[str, Any] = field(default_factory=dict)  # other PPOCConfig fields, all runs

    def __post_init__(self) -> None:
        for name in ("seeds", "sweep_seeds", "ppo_seeds", "steps", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("check_states", "check_rollouts"):
            if getattr(self, name) < 2:
                raise ValueError(f"{name} must be >= 2, got {getattr(self, name)!r}")
        if not self.envs or self.sweep_env not in self.envs:
            raise ValueError(f"the sweep task {self.sweep_env!r} must be one of {self.envs}")
        if 0.0 not in self.psi_grid or any(p < 0 for p in self.psi_grid):
            raise ValueError(f"psi_grid must hold 0 (PPOC) and no negative psi: {self.psi_grid}")
        if self.psi is not None and not self.psi > 0:
            raise ValueError(f"psi of Safe-PPOC must be > 0, got {self.psi!r}")
        if "variance_target" in self.extra:
            raise ValueError("set Fig. 5's variance target with variance_target, not in extra")
        if not 0 < self.tolerance <= 1:
            raise ValueError(f"tolerance must be in (0, 1], got {self.tolerance!r}")


def entry(
    env: str, options: int, psi: float, seeds: range, target: str | None = None
) -> dict[str, Any]:
    run: dict[str, Any] = {"env": env, "n_options": options, "psi": float(psi)}
    if target is not None:  # else the variance target of the file's [base]
        run["variance_target"] = target
    return run | {"seeds": list(seeds)}


def new_arm_runs(settings: Fig5Settings, new_psi_star: float | None) -> list[dict[str, Any]]:
    """The Safe-PPOC arm with ``settings.new_target``: its psi sweep (stage 3) on the sweep task,
    and with its own psi* (``new_psi_star``, stage 4) on ``seeds`` seeds of every task. PPOC and
    PPO are the runs of stages 1-2 (their path is unchanged: benchmarks/baseline_unchanged.py)."""
    s, t = settings, settings.new_target
    runs = [entry(s.sweep_env, 2, psi, range(s.sweep_seeds), t) for psi in s.psi_grid if psi > 0]
    if new_psi_star is None:
        return runs
    swept = new_psi_star in s.psi_grid
    for env in s.envs:
        first = s.sweep_seeds if env == s.sweep_env and swept else 0
        if first < s.seeds:
            runs.append(entry(env, 2, new_psi_star, range(first, s.seeds), t))
    return runs


def stage_runs(settings: Fig5Settings, psi_star: float | None) -> list[dict[str, Any]]:
    """The ``[[runs]]`` entries of stage 1 (``psi_star`` None) or of stage 2, in start order."""
    s = settings
    runs = [entry(s.sweep_env, 2, psi, range(s.sweep_seeds)) for psi in s.psi_grid]
    if s.seeds > s.sweep_seeds:
        runs.append(entry(s.sweep_env, 2, 0.0, range(s.sweep_seeds, s.seeds)))
    runs.append(entry(s.sweep_env, 1, 0.0, range(s.ppo_seeds)))
    for env in s.envs:
        if env != s.sweep_env:
            runs.append(entry(env, 2, 0.0, range(s.seeds)))
            runs.append(entry(env, 1, 0.0, range(s.ppo_seeds)))
    if psi_star is None:
        return runs
    swept = psi_star in s.psi_grid
    for env in s.envs:
        first = s.sweep_seeds if env == s.sweep_env and swept else 0
        if first < s.seeds:
            runs.append(entry(env, 2, psi_star, range(first, s.seeds)))
    return runs


def sweep_text(
    settings: Fig5Settings,
    psi_star: float | None,
    new_arm: bool = False,
    new_psi_star: float | None = None,
) -> str:
    """The sweep file of a stage (TOML): 1 (``psi_star`` None), 2, and with ``new_arm`` the
    stages of the Safe-PPOC arm with the new variance target, 3 (its psi sweep) and 4 (its
    psi*): each stage holds every run of the stages before it."""
    if new_arm and psi_star is None:
        raise ValueError("the new target's arm comes after stage 2: give stage 2's psi")
    stage = 1 if psi_star is None else 2 if not new_arm else 3 if new_psi_star is None else 4
    lines = [
        f"# Fig. 5, stage {stage} (written by safeoc reproduce mujoco)",
        'trainer = "deep"',
        'name = "fig5"',
        f"eval_episodes = {settings.eval_episodes}",
        "",
        "[base]",
        f"total_steps = {settings.steps}",
        f"variance_target = {json.dumps(settings.variance_target)}",
        f"compiler = {json.dumps(PRESET_COMPILER)}",
    ]
    lines += [f"{k} = {json.dumps(v)}" for k, v in sorted(settings.extra.items())]
    runs = stage_runs(settings, psi_star)
    runs += new_arm_runs(settings, new_psi_star) if new_arm else []
    for run in runs:
        lines += ["", "[[runs]]"] + [f"{k} = {json.dumps(v)}" for k, v in run.items()]
    return "\n".join(lines) + "\n"


# -- the psi rule ------------------------------------------------------------------------------


def row_target(row: dict[str, Any], settings: Fig5Settings) -> str:
    """A result row's variance target (rows of runs that did not set it: the files' [base])."""
    target = row.get("variance_target")
    return target if isinstance(target, str) else settings.variance_target


def choose_psi(
    rows: list[dict[str, Any]], settings: Fig5Settings, target: str | None = None
) -> dict[str, Any]:
    """psi*: the largest psi > 0 of the sweep whose mean final return over its seeds is at
    least ``tolerance`` x the mean final return of PPOC (psi = 0) on the same seeds, on the sweep
    task (``runs.deep_final_return``: the mean of the last 50 logged returns, as in the
    report's tables and result.json). With no
    such psi, the smallest psi > 0 of the grid (and the report says so). ``target``: the
    variance target of the Safe-PPOC runs swept (default: ``settings.variance_target``)."""
    target = target or settings.variance_target
    seeds = set(range(settings.sweep_seeds))
    means = {}
    for psi in settings.psi_grid:
        values = [
            r["final_return"]
            for r in rows
            if r["env"] == settings.sweep_env
            and r["n_options"] == 2
            and float(r["psi"]) == psi
            and (psi == 0 or row_target(r, settings) == target)
            and r["seed"] in seeds
        ]
        if len(values) != len(seeds):
            raise ValueError(
                f"the psi sweep of {target} is not finished: psi {psi} has {len(values)} of "
                f"{len(seeds)} runs"
            )
        means[psi] = float(np.mean(values))
    bar = settings.tolerance * means[0.0]
    within = [psi for psi in settings.psi_grid if psi > 0 and means[psi] >= bar]
    fallback = not within
    psi_star = max(within) if within else min(p for p in settings.psi_grid if p > 0)
    return {
        "psi_star": psi_star,
        "mean_final_return_by_psi": {str(k): v for k, v in means.items()},
        "bar": bar,
        "no_psi_within_bar": fallback,
    }


# -- reading runs ------------------------------------------------------------------------------


@dataclass
class Run:
    """One finished run's files."""

    name: str
    env: str
    options: int
    psi: float
    seed: int
    steps: np.ndarray
    returns: np.ndarray
    psi_adv_ratio: np.ndarray
    final_return: float
    eval_std: float
    eval_mean: float
    target: str = "td"  # the variance target (configs written before it was a setting: td)

    @property
    def algorithm(self) -> str:
        return "PPO" if self.options == 1 else ("PPOC" if self.psi == 0 else "Safe-PPOC")


def read_run(folder: Path) -> Run | None:
    """A finished run (``result.json`` present), or None."""
    run = RunFolder(folder)
    if not run.is_finished():
        return None
    cfg = run.read_settings()
    progress = run.read_progress()
    nan = np.full(len(progress), np.nan)
    column = lambda key: progress[key].to_numpy(float) if key in progress else nan  # noqa: E731
    stochastic = (run.read_evaluation() or {}).get("stochastic", {})
    return Run(
        name=folder.name,
        env=cfg["env"],
        options=int(cfg["n_options"]),
        psi=float(cfg["psi"]),
        seed=int(cfg["seed"]),
        steps=column("global_step"),
        returns=column("episodic_return"),
        psi_adv_ratio=column("psi_adv_ratio"),
        final_return=deep_final_return(progress["episodic_return"]),
        eval_std=float(stochastic.get("std_return", float("nan"))),
        eval_mean=float(stochastic.get("mean_return", float("nan"))),
        target=str(cfg.get("variance_target", "td")),
    )


def read_runs(runs_dir: Path) -> list[Run]:
    """The finished runs of ``runs_dir``, one per task, options, psi, target and seed
    (``refuse_two_runs_of_one_setting``)."""
    found = [read_run(p) for p in sorted(runs_dir.iterdir()) if p.is_dir()]
    runs = [r for r in found if r is not None]
    keyed = [
        ((r.env, "options", r.options, "psi", r.psi, r.target, "seed", r.seed), r.name)
        for r in runs
    ]
    refuse_two_runs_of_one_setting(runs_dir, keyed)
    return runs


# -- statistics --------------------------------------------------------------------------------


def group_stats(runs: list[Run], seed: int) -> dict[str, Any]:
    """One algorithm on one task: final returns (mean of the last ``LAST`` logged returns of
    each seed), their mean and IQM with 95% bootstrap CIs, the across-seed std, the mean
    within-run std over the last ``LAST`` updates, the evaluation's per-episode std, psi's
    logged effect."""
    final = np.array([r.final_return for r in runs])
    within = np.array([np.nanstd(r.returns[-LAST:], ddof=1) for r in runs])
    return {
        "seeds": sorted(r.seed for r in runs),
        "psi": runs[0].psi,
        "per_seed_final_return": final.tolist(),
        "final_return_mean": float(final.mean()),
        "final_return_mean_ci95": bootstrap_interval((final,), mean_stat, RESAMPLES, seed),
        "final_return_iqm": iqm(final),
        "final_return_iqm_ci95": bootstrap_interval((final,), iqm_stat, RESAMPLES, seed),
        "std_across_seeds": float(sample_std(final)),
        "within_run_std_last_updates": float(within.mean()),
        "eval_episode_std_mean": float(np.mean([r.eval_std for r in runs])),
        "eval_mean_return": float(np.mean([r.eval_mean for r in runs])),
        "psi_adv_ratio_last_updates": float(
            np.mean([np.nanmean(r.psi_adv_ratio[-LAST:]) for r in runs])
        ),
        "psi_adv_ratio_all_updates": float(np.mean([np.nanmean(r.psi_adv_ratio) for r in runs])),
    }


def compare(safe: list[Run], ppoc: list[Run], seed: int) -> dict[str, Any]:
    """Safe-PPOC against PPOC on one task: the ratios of across-seed std, of mean final return
    and of mean per-episode evaluation std (95% bootstrap CIs, seeds resampled within each
    algorithm), and the Brown-Forsythe (Levene, median-centred) test of equal spread."""
    x = np.array([r.final_return for r in safe])
    y = np.array([r.final_return for r in ppoc])
    ex, ey = np.array([r.eval_std for r in safe]), np.array([r.eval_std for r in ppoc])
    return {
        "std_ratio": float(std_ratio(x, y)),
        "std_ratio_ci95": bootstrap_interval((x, y), std_ratio, RESAMPLES, seed),
        "levene_p": float(stats.levene(x, y, center="median").pvalue),
        "return_ratio": float(mean_ratio(x, y)),
        "return_ratio_ci95": bootstrap_interval((x, y), mean_ratio, RESAMPLES, seed),
        "eval_std_ratio": float(mean_ratio(ex, ey)),
        "eval_std_ratio_ci95": bootstrap_interval((ex, ey), mean_ratio, RESAMPLES, seed),
    }


CLAIM_RULES = (
    "Claims, Safe-PPOC against PPOC on each task, decided by these rules fixed before the "
    "results (95% bootstrap CIs, seeds resampled within each algorithm):\n\n"
    "- **lower variation across seeds** (the paper's Fig. 5 claim): *reproduced* if the CI of "
    "std(Safe-PPOC) / std(PPOC) of the final returns lies below 1 and the Brown-Forsythe test "
    "gives p < 0.05; *not reproduced* if the ratio is >= 1; *inconclusive* otherwise;\n"
    "- **comparable return**: *reproduced* if the ratio of mean final returns is >= 0.9 and its "
    "CI reaches 1; *not reproduced* if the CI lies below 0.9; *inconclusive* otherwise;\n"
    "- **lower per-episode spread of the final policy** (what the variance critic penalises; "
    "20 stochastic evaluation episodes per seed): *reproduced* if the CI of the ratio of mean "
    "per-episode std lies below 1; *not reproduced* if the ratio is >= 1; *inconclusive* "
    "otherwise."
)


def verdicts(c: dict[str, Any]) -> dict[str, str]:
    """The claim table's entries by ``CLAIM_RULES``."""

    def spread(ratio: float, ci: tuple[float, float], extra: bool = True) -> str:
        if ratio >= 1:
            return "not reproduced"
        return "reproduced" if ci[1] < 1 and extra else "inconclusive"

    ret, ret_ci = c["return_ratio"], c["return_ratio_ci95"]
    if ret >= 0.9 and ret_ci[1] >= 1:
        comparable = "reproduced"
    elif ret_ci[1] < 0.9:
        comparable = "not reproduced"
    else:
        comparable = "inconclusive"
    return {
        "lower variation across seeds": spread(
            c["std_ratio"], c["std_ratio_ci95"], c["levene_p"] < 0.05
        ),
        "comparable return": comparable,
        "lower per-episode spread": spread(c["eval_std_ratio"], c["eval_std_ratio_ci95"]),
    }


def main_runs_psi(runs: list[Run], settings: Fig5Settings) -> float | None:
    """The psi that stage 2 trained Safe-PPOC with: the one psi > 0 of the option runs on the
    tasks other than the sweep's (None before stage 2, or if they disagree)."""
    found = {
        r.psi
        for r in runs
        if r.env in settings.envs
        and r.env != settings.sweep_env
        and r.options == 2
        and r.psi > 0
        and r.target == settings.variance_target
    }
    return found.pop() if len(found) == 1 else None


# Settings that say what a launch trains and checks, not what the finished runs show: left out
# of summary.json, so that --report-only writes the same file with or without them.
LAUNCH_ONLY = ("new_arm", "check_states", "check_rollouts")


def reported_settings(settings: Fig5Settings) -> dict[str, Any]:
    """The ``settings`` summary.json records: all but ``LAUNCH_ONLY``."""
    return {k: v for k, v in asdict(settings).items() if k not in LAUNCH_ONLY}


def summarise(runs: list[Run], settings: Fig5Settings, psi_rule: dict[str, Any]) -> dict[str, Any]:
    """Everything the report shows, from the finished runs: Safe-PPOC is psi_rule's
    ``main_runs_psi`` where stage 2 has run, its ``psi_star`` otherwise."""
    psi_star = psi_rule.get("main_runs_psi") or psi_rule["psi_star"]
    new_rule = new_arm_rule(runs, settings)
    new_psi = new_rule["psi_star"] if new_rule else None
    out: dict[str, Any] = {"settings": reported_settings(settings), "psi_rule": psi_rule}
    out["tasks"] = {}
    if new_rule:
        out["psi_rule_new"] = new_rule
    for k, env in enumerate(settings.envs):
        groups = {
            "PPO": [r for r in runs if r.env == env and r.options == 1],
            "PPOC": [r for r in runs if r.env == env and r.options == 2 and r.psi == 0],
            "Safe-PPOC": [
                r
                for r in runs
                if r.env == env
                and r.options == 2
                and r.psi == psi_star
                and r.target == settings.variance_target
            ],
        }
        if new_psi is not None:
            groups[new_arm_name(settings)] = [
                r
                for r in runs
                if r.env == env
                and r.options == 2
                and r.psi == new_psi
                and r.target == settings.new_target
            ]
        for name in ("PPOC", "Safe-PPOC", new_arm_name(settings)):
            if name in groups:
                groups[name] = [r for r in groups[name] if r.seed < settings.seeds]
        task: dict[str, Any] = {
            name: group_stats(g, seed=k) for name, g in groups.items() if len(g) >= 2
        }
        # Claims are decided on every planned seed of both arms, never on the runs so far.
        planned = list(range(settings.seeds))
        unfinished = {
            name: len(groups[name])
            for name in ("PPOC", "Safe-PPOC", new_arm_name(settings))
            if name in groups and sorted(r.seed for r in groups[name]) != planned
        }
        if unfinished:
            task["unfinished"] = unfinished
        for arm, key in (("Safe-PPOC", ""), (new_arm_name(settings), "_new")):
            if arm in task and "PPOC" in task and not {arm, "PPOC"} & set(unfinished):
                task[f"comparison{key}"] = compare(groups[arm], groups["PPOC"], seed=k)
                task[f"claims{key}"] = verdicts(task[f"comparison{key}"])
        task["curves"] = {name: curve(g) for name, g in groups.items() if g}
        out["tasks"][env] = task
    out["psi_sweep"] = psi_sweep(runs, settings, settings.variance_target, with_ppoc=True)
    new_sweep = psi_sweep(runs, settings, settings.new_target, with_ppoc=False)
    if new_sweep:
        out["psi_sweep_new"] = new_sweep
    return out


def psi_sweep(
    runs: list[Run], settings: Fig5Settings, target: str, with_ppoc: bool
) -> dict[str, Any]:
    """``group_stats`` per psi of the sweep (seeds below ``sweep_seeds``, at least 2) of the
    Safe-PPOC runs with ``target``, and PPOC's at psi 0 if ``with_ppoc``."""
    sweep = {}
    for psi in settings.psi_grid:
        if psi == 0 and not with_ppoc:
            continue
        g = [
            r
            for r in runs
            if r.env == settings.sweep_env
            and r.options == 2
            and r.psi == psi
            and (psi == 0 or r.target == target)
            and r.seed < settings.sweep_seeds
        ]
        if len(g) >= 2:
            sweep[str(psi)] = group_stats(g, seed=100)
    return sweep


def rule_rows(runs: list[Run]) -> list[dict[str, Any]]:
    """The rows ``choose_psi`` reads, one per finished run."""
    return [
        {
            "env": r.env,
            "n_options": r.options,
            "psi": r.psi,
            "seed": r.seed,
            "final_return": r.final_return,
            "variance_target": r.target,
        }
        for r in runs
    ]


def new_arm_name(settings: Fig5Settings) -> str:
    return f"Safe-PPOC ({settings.new_target})"


def new_arm_rule(runs: list[Run], settings: Fig5Settings) -> dict[str, Any] | None:
    """psi* of the new target's arm by ``choose_psi`` once its sweep (stage 3) is finished."""
    if settings.new_target == settings.variance_target or not any(
        r.target == settings.new_target and r.psi > 0 for r in runs
    ):
        return None
    try:
        return choose_psi(rule_rows(runs), settings, settings.new_target)
    except ValueError:
        return None


def curve(runs: list[Run]) -> dict[str, list[float]]:
    n = min(len(r.returns) for r in runs)
    returns = np.stack([r.returns[:n] for r in runs])
    return {
        "steps": runs[0].steps[:n].tolist(),
        "mean": np.nanmean(returns, 0).tolist(),
        "std": np.nan_to_num(sample_std(returns, 0)).tolist(),
        "seeds": [r.seed for r in runs],
    }


# -- figures and report ------------------------------------------------------------------------


def figure_name(env: str) -> str:
    return f"fig5_{env.lower().replace('-', '_')}.png"


def ci(values: tuple[float, float] | list[float]) -> str:
    return f"[{values[0]:.4g}, {values[1]:.4g}]"


def render_report(summary: dict[str, Any]) -> str:
    s, rule = summary["settings"], summary["psi_rule"]
    lines = [
        "# Fig. 5 at the paper's scale: PPO, PPOC and Safe-PPOC",
        "",
        "```",
        "safeoc reproduce mujoco --out DIR   # the two sweeps, the evaluation, this report",
        "```",
        "",
        f"Tasks {', '.join(s['envs'])}; {s['steps']:,} environment steps per run; PPOC and "
        f"Safe-PPOC {s['seeds']} seeds each (the same seeds), PPO {s['ppo_seeds']} seeds; the psi "
        f"sweep on {s['sweep_env']} over psi in {{{', '.join(str(p) for p in s['psi_grid'])}}}, "
        f"{s['sweep_seeds']} seeds. Return: the mean of the last 100 training episodes, logged at "
        f"every update; final return: its mean over the last {LAST} updates of a run. psi acts "
        "on the scaled reward (reward / running std of the discounted return; docs/deep.md). "
        "Every std is the sample std (ddof 1). IQM: the interquartile mean (rliable's "
        "definition, scipy.stats.trim_mean 0.25); its CI is the percentile bootstrap over seeds, "
        "which is rliable's stratified bootstrap for a single task.",
        "",
        summary.get("provenance", ""),
        "",
        "## psi* (rule fixed before the main runs)",
        "",
        *psi_rule_lines(s, rule),
        "",
        CLAIM_RULES,
        "",
    ]
    for env, task in summary["tasks"].items():
        if not task["curves"]:
            lines += [f"## {env}", "", "No finished runs yet.", ""]
            continue
        lines += [f"## {env}", "", f"![{env}]({figure_name(env)})", ""]
        lines += [
            "| algorithm | seeds | final return: mean [95% CI] | IQM [95% CI] | std across seeds "
            f"| within-run std (last {LAST}) | per-episode std at evaluation | std(psi A_sigma) / "
            "std(A_Q), last 50 updates |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for name in (*ALGORITHMS, f"Safe-PPOC ({s['new_target']})"):
            if name not in task:
                continue
            g = task[name]
            lines.append(
                f"| {name} (psi {g['psi']}) | {len(g['seeds'])} | {g['final_return_mean']:.1f} "
                f"{ci(g['final_return_mean_ci95'])} | {g['final_return_iqm']:.1f} "
                f"{ci(g['final_return_iqm_ci95'])} | {g['std_across_seeds']:.1f} | "
                f"{g['within_run_std_last_updates']:.1f} | {g['eval_episode_std_mean']:.1f} | "
                f"{g['psi_adv_ratio_last_updates']:.3g} |"
            )
        for name, count in task.get("unfinished", {}).items():
            if name in task:
                lines += [
                    "",
                    f"{name}: {count} of {s['seeds']} seeds finished; its claims are decided "
                    "once every seed is.",
                ]
        if "comparison" in task:
            c = task["comparison"]
            lines += [
                "",
                f"Safe-PPOC / PPOC: std across seeds {c['std_ratio']:.3g} "
                f"{ci(c['std_ratio_ci95'])} (Brown-Forsythe p = {c['levene_p']:.3g}); mean final "
                f"return {c['return_ratio']:.3g} {ci(c['return_ratio_ci95'])}; per-episode std "
                f"at evaluation {c['eval_std_ratio']:.3g} {ci(c['eval_std_ratio_ci95'])}.",
                "",
                "| claim | verdict |",
                "|---|---|",
                *(f"| {k} | {v} |" for k, v in task["claims"].items()),
            ]
        if "comparison_new" in task:
            c = task["comparison_new"]
            lines += [
                "",
                f"Safe-PPOC ({s['new_target']}) / PPOC: std across seeds {c['std_ratio']:.3g} "
                f"{ci(c['std_ratio_ci95'])} (Brown-Forsythe p = {c['levene_p']:.3g}); mean final "
                f"return {c['return_ratio']:.3g} {ci(c['return_ratio_ci95'])}; per-episode std "
                f"at evaluation {c['eval_std_ratio']:.3g} {ci(c['eval_std_ratio_ci95'])}.",
                "",
                f"| claim, Safe-PPOC ({s['new_target']}) | verdict |",
                "|---|---|",
                *(f"| {k} | {v} |" for k, v in task["claims_new"].items()),
            ]
        lines.append("")
    lines += calibration_lines(summary.get("critic_calibration"))
    lines += arm_check_lines(summary.get("arm_checks", []))
    if summary["psi_sweep"]:
        lines += [
            f"## The psi sweep on {s['sweep_env']}",
            "",
            "![risk and return](risk_return.png)",
            "",
            "| psi | seeds | final return: mean [95% CI] | std across seeds | per-episode std at "
            "evaluation | std(psi A_sigma) / std(A_Q), last 50 updates |",
            "|---|---|---|---|---|---|",
        ]
        for psi, g in summary["psi_sweep"].items():
            lines.append(
                f"| {psi} | {len(g['seeds'])} | {g['final_return_mean']:.1f} "
                f"{ci(g['final_return_mean_ci95'])} | {g['std_across_seeds']:.1f} | "
                f"{g['eval_episode_std_mean']:.1f} | {g['psi_adv_ratio_last_updates']:.3g} |"
            )
        lines.append("")
    lines += new_sweep_lines(summary)
    lines += ["## What the variance penalty buys", "", plain_paragraph(summary), ""]
    return "\n".join(lines)


def new_sweep_lines(summary: dict[str, Any]) -> list[str]:
    """The psi sweep and psi* of the Safe-PPOC arm with the new target (stages 3-4)."""
    s, sweep = summary["settings"], summary.get("psi_sweep_new")
    if not sweep:
        return []
    lines = [
        f"## The psi sweep of Safe-PPOC ({s['new_target']}) on {s['sweep_env']}",
        "",
        "Its points are beside the paper's target's in the risk-return figure above.",
        "",
        "| psi | seeds | final return: mean [95% CI] | std across seeds | per-episode std at "
        "evaluation |",
        "|---|---|---|---|---|",
    ]
    for psi, g in sweep.items():
        lines.append(
            f"| {psi} | {len(g['seeds'])} | {g['final_return_mean']:.1f} "
            f"{ci(g['final_return_mean_ci95'])} | {g['std_across_seeds']:.1f} | "
            f"{g['eval_episode_std_mean']:.1f} |"
        )
    rule = summary.get("psi_rule_new")
    if rule:
        fallback = " (no psi reached the bar: the smallest psi of the grid)"
        lines += [
            "",
            f"By the rule of psi* (bar {rule['bar']:.1f}): **psi* = {rule['psi_star']}**"
            + (fallback if rule["no_psi_within_bar"] else ""),
        ]
    else:
        lines += ["", "The sweep is unfinished: its psi* is not chosen yet."]
    return [*lines, ""]


def arm_sentence(
    env: str, arm: str, target: str, psi: float, c: dict[str, Any], claims: dict[str, str]
) -> str:
    """One Safe-PPOC arm against PPOC on one task, in words, each number with its verdict."""
    from safeoc.experiments.risky_mujoco import relative_size

    def size(ratio: float) -> str:
        return relative_size(ratio, of="PPOC's")

    return (
        f"On {env}, Safe-PPOC with {arm} (`{target}`, psi {psi}) makes the per-episode spread "
        f"of the final policy's return {size(c['eval_std_ratio'])} (lower per-episode spread: "
        f"{claims['lower per-episode spread']}) and the spread of final returns across seeds "
        f"{size(c['std_ratio'])} (lower variation across seeds, the paper's claim: "
        f"{claims['lower variation across seeds']}), for a mean final return "
        f"{size(c['return_ratio'])} (comparable return: {claims['comparable return']})."
    )


def plain_paragraph(summary: dict[str, Any]) -> str:
    """The closing paragraph, in words: each Safe-PPOC arm against PPOC on each task, then per
    arm how many of the tasks it was compared on reproduce each claim."""
    s = summary["settings"]
    arms = (
        ("comparison", "claims", "Safe-PPOC", "the paper's target", s["variance_target"]),
        (
            "comparison_new",
            "claims_new",
            f"Safe-PPOC ({s['new_target']})",
            "the default target",
            s["new_target"],
        ),
    )
    parts, tallies = [], []
    for key, claims_key, name, arm, target in arms:
        decided = {e: t for e, t in summary["tasks"].items() if key in t}
        for env, task in decided.items():
            parts.append(
                arm_sentence(env, arm, target, task[name]["psi"], task[key], task[claims_key])
            )
        if decided:
            counts = [
                f"{claim} on {sum(t[claims_key][claim] == 'reproduced' for t in decided.values())}"
                for claim in next(iter(decided.values()))[claims_key]
            ]
            n = len(decided)
            tallies.append(f"with {arm}, of {n} task{'s' * (n > 1)}, " + ", ".join(counts))
    if not parts:
        return "Not decided yet: no task has finished runs of both Safe-PPOC and PPOC."
    parts.append("Reproduced: " + "; ".join(tallies) + ".")
    return " ".join(parts)


CALIBRATION_FILE = "critic_calibration.json"


def calibration_lines(calibration: dict[str, Any] | None) -> list[str]:
    """The section on the paper's variance target against the Monte Carlo oracle, from
    ``critic_calibration.json`` (written by ``safeoc reproduce critic-study --fig5-out``)."""
    if not calibration:
        return []
    lines = [
        "## The variance critic against Monte Carlo: the bias of the paper's target",
        "",
        "The runs above learn sigma with the paper's target (delta^2 reward, gamma^2 discount). "
        "Its calibration, measured by `safeoc check-critic` on the critic study's runs of these "
        "tasks (one seed, every target trained side by side; "
        f"[{calibration['source']}]({calibration['source']})): median sigma / Monte Carlo "
        "variance [interquartile range] and the share of states within a factor 2, against the "
        "constant predictor (the mean MC variance everywhere) and the `deviation` target. In "
        "those runs psi acts through the `deviation` head (psi 0: PPOC, no head acts); a ratio "
        "above 1 is an overestimate, which psi then penalises as if it were risk.",
        "",
        "| task | psi | step | paper's target (td) | deviation | constant | (Q - MC mean)^2 / "
        "MC variance |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in calibration["checks"]:
        cells = []
        for name in ("td", "deviation", "constant"):
            e = c["variance"][name]
            low, high = e["ratio_iqr"]
            cells.append(
                f"{e['median_ratio']:.2f} [{low:.2f}, {high:.2f}], "
                f"{100 * e['within_factor_2']:.0f}%"
            )
        lines.append(
            f"| {c['env']} | {c['psi']} | {c['step']:,} | " + " | ".join(cells) + f" | "
            f"{c['floor']:.2f} |"
        )
    if calibration.get("note"):
        lines += ["", calibration["note"]]
    return [*lines, ""]


def psi_rule_lines(s: dict[str, Any], rule: dict[str, Any]) -> list[str]:
    """The psi* section: the rule, the sweep's means and the choice (or a fixed psi)."""
    from safeoc.experiments.risky_mujoco import seeds_text

    if not rule["mean_final_return_by_psi"]:
        return [f"**psi* = {rule['psi_star']}**, fixed by `--psi` (the rule was not applied)."]
    means = rule["mean_final_return_by_psi"]
    fallback = " (no psi reached the bar: the smallest psi of the grid)"
    return [
        f"The largest psi of the sweep whose mean final return (as in every table here: the "
        f"mean over the last {LAST} updates) over {seeds_text(s['sweep_seeds'])} is at least "
        f"{s['tolerance']:.0%} of PPOC's (psi = 0) on {s['sweep_env']}: bar {rule['bar']:.1f}.",
        "",
        "| psi | " + " | ".join(means) + " |",
        "|---|" + "---|" * len(means),
        "| mean final return | " + " | ".join(f"{v:.1f}" for v in means.values()) + " |",
        "",
        f"**psi* = {rule['psi_star']}**" + (fallback if rule["no_psi_within_bar"] else ""),
        *main_runs_psi_lines(rule),
    ]


def main_runs_psi_lines(rule: dict[str, Any]) -> list[str]:
    """A warning, where stage 2's runs were trained with a psi other than the rule's psi*."""
    trained = rule.get("main_runs_psi")
    if trained is None or trained == rule["psi_star"]:
        return []
    return [
        "",
        f"**The main runs (stage 2) were trained with psi = {trained}, not the psi* = "
        f"{rule['psi_star']} that the rule gives on these runs**: stage 2 was launched with the "
        "psi* of an earlier definition of the final return (the mean of the last 10 logged "
        "returns; CHANGELOG). Every table below is of the runs as trained.",
    ]


PROVENANCE_FILE = "provenance.json"


PACKAGE = Path(__file__).resolve().parents[1]  # the safeoc package's source folder


def git_output(*args: str, where: Path = PACKAGE) -> str | None:
    """A git command's output, run in ``where``, or None outside git."""
    import subprocess

    try:
        done = subprocess.run(["git", *args], cwd=where, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def code_commit(package: Path = PACKAGE) -> str | None:
    """The git commit of the source tree safeoc runs from, marked when the tracked files of
    ``package`` (the code that trains) have uncommitted changes; results, docs and the other
    files of the checkout do not count. None outside a git checkout."""
    commit = git_output("rev-parse", "HEAD", where=package)
    if not commit:
        return None
    dirty = git_output("status", "--porcelain", "--untracked-files=no", "--", ".", where=package)
    return commit + (" (with uncommitted changes)" if dirty else "")


def record_provenance(out: Path) -> None:
    """Write ``provenance.json`` (the training code's commit) unless the folder has one; a
    later commit launching the experiment again (to resume its runs or add new ones) is added
    under ``resumed_by``."""
    import safeoc

    path = out / PROVENANCE_FILE
    now = {"commit": code_commit(), "safeoc_version": safeoc.__version__}
    if not path.is_file():
        write_json(path, now)
        return
    saved = read_json(path)
    if saved.get("commit") != now["commit"] and now not in saved.get("resumed_by", []):
        write_json(path, saved | {"resumed_by": [*saved.get("resumed_by", []), now]})


def provenance_line(out: Path) -> str:
    """The report's sentence on the code that trained the runs."""
    path = out / PROVENANCE_FILE
    if not path.is_file():
        return "The commit that trained these runs is not recorded (no provenance.json)."
    saved = read_json(path)
    line = f"Trained by safeoc commit `{saved.get('commit') or 'unknown'}`"
    later = [r.get("commit") or "unknown" for r in saved.get("resumed_by", [])]
    if not later:
        return line + "."
    again = ", ".join(f"`{c}`" for c in later)
    return f"{line}; launched again (resuming runs or adding new ones) by {again}."


def report_mujoco(out: Path, settings: Fig5Settings) -> dict[str, Any]:
    """Summary, figures and report from the finished runs in ``out/runs``."""
    runs = read_runs(out / "runs")
    rows = rule_rows(runs)
    psi_rule = (
        {
            "psi_star": settings.psi,
            "mean_final_return_by_psi": {},
            "bar": float("nan"),
            "no_psi_within_bar": False,
        }
        if settings.psi is not None
        else choose_psi(rows, settings)
    )
    psi_rule["main_runs_psi"] = main_runs_psi(runs, settings)
    summary = summarise(runs, settings, psi_rule)
    summary["arm_checks"] = arm_check_rows(out, runs, settings.envs, settings.variance_target)
    summary["provenance"] = provenance_line(out)
    if (out / CALIBRATION_FILE).is_file():
        summary["critic_calibration"] = read_json(out / CALIBRATION_FILE)
    from safeoc.plotting.fig5 import save_psi_sweep, save_task_figure

    for env, task in summary["tasks"].items():
        if task["curves"]:
            save_task_figure(out / figure_name(env), env, task, LAST)
    if summary["psi_sweep"]:
        save_psi_sweep(
            out / "risk_return.png",
            summary["psi_sweep"],
            settings.sweep_env,
            summary.get("psi_sweep_new"),
            settings.new_target,
            settings.variance_target,
        )
    write_json(out / "summary.json", summary)
    write_text(out / "report.md", render_report(summary))
    return summary


# -- the whole experiment ----------------------------------------------------------------------


def evaluate_missing(runs_dir: Path, episodes: int, echo: Callable[[str], None]) -> None:
    """Evaluate every finished run that has a checkpoint and no evaluation yet."""
    from safeoc.deep.evaluate import evaluate_deep
    from safeoc.deep.training import TRAINER

    for folder in sorted(p for p in runs_dir.iterdir() if p.is_dir()):
        run = RunFolder(folder)
        done = run.is_finished() and run.has_checkpoint(TRAINER)
        if done and run.read_evaluation() is None:
            evaluate_deep(folder, episodes=episodes)
            echo(f"evaluated {folder.name}")


def reproduce_mujoco(
    out: str | os.PathLike[str],
    settings: Fig5Settings,
    backend: str = "local",
    workers: int = 1,
    address: str | None = None,
    report_only: bool = False,
    echo: Callable[[str], None] = print,
) -> dict[str, Any]:
    """The two sweeps, the evaluation and the report (see the module docstring)."""
    from safeoc.experiments.sweeps import load_results, run_stage

    folder = Path(out)
    runs_dir = folder / "runs"
    if report_only:
        if not runs_dir.is_dir():
            raise ValueError(f"{runs_dir} holds no runs to report on")
        return report_mujoco(folder, settings)

    def stage(number: int, text: str) -> None:
        path = folder / f"fig5_stage{number}.toml"
        run_stage(path, text, runs_dir, backend, workers, address, echo)

    def rule(target: str | None = None) -> float:
        frame, _ = load_results(runs_dir)
        return choose_psi(frame.to_dict("records"), settings, target)["psi_star"]

    with made_folder(folder):
        record_provenance(folder)
    stage(1, sweep_text(settings, None))
    psi_star = settings.psi if settings.psi is not None else rule()
    trained = main_runs_psi(read_runs(runs_dir), settings)
    if trained is not None and trained != psi_star:
        echo(f"note: stage 2 was trained with psi {trained}, not psi* {psi_star}; it goes on")
        psi_star = trained
    echo(f"psi* = {psi_star}")
    stage(2, sweep_text(settings, psi_star))
    if settings.new_arm:
        stage(3, sweep_text(settings, psi_star, new_arm=True))
        new_psi = rule(settings.new_target)
        echo(f"psi* of {settings.new_target} = {new_psi}")
        stage(4, sweep_text(settings, psi_star, new_arm=True, new_psi_star=new_psi))
    evaluate_missing(runs_dir, settings.eval_episodes, echo)
    if settings.new_arm:
        checked = arm_check_runs(read_runs(runs_dir), settings, psi_star, new_psi)
        check_arms(
            [runs_dir / name for name in checked],
            folder,
            folder / RETRAINED_DIR,
            settings.check_states,
            settings.check_rollouts,
            workers,
            echo,
        )
    return report_mujoco(folder, settings)


def arm_check_runs(
    runs: list[Run], settings: Fig5Settings, psi_star: float, new_psi: float
) -> list[str]:
    """The run checked by the oracle for each Safe-PPOC arm on each task: seed 0 of the paper's
    target at ``psi_star`` and of the new target at ``new_psi``."""
    arms = ((settings.variance_target, psi_star), (settings.new_target, new_psi))
    return [
        r.name
        for env in settings.envs
        for target, psi in arms
        for r in runs
        if (r.env, r.options, r.psi, r.target, r.seed) == (env, 2, psi, target, 0)
    ]
