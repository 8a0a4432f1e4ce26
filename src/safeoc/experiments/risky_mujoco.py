"""Safe-PPOC on the risky MuJoCo tasks: PPOC against Safe-PPOC with the paper's variance target
and with the default one, over many seeds, with rules fixed before any main run.

``safeoc reproduce risky-mujoco --out DIR`` is two sweeps of the project's sweep runner
(``experiments/sweeps.py``: finished runs skipped, unfinished ones resumed, locally or on Ray)
into ``DIR/runs``; every run's final policy is evaluated over ``eval_episodes`` episodes as
soon as it finishes (the sweep file's ``eval_episodes``):

1. stage 1, every run that does not depend on a psi*: for each variance target, the psi sweep
   on ``sweep_env`` (``psi_grid`` x ``sweep_seeds``, 2 options) and PPOC (psi 0) on ``seeds``
   seeds of every task;
2. psi* per target by the rule stated before any result (``choose_psis``): the largest psi of
   the target's sweep whose mean final return over its seeds is at least ``tolerance`` x
   PPOC's on the same seeds (the smallest psi of the grid when none is);
3. stage 2: the same runs plus Safe-PPOC with each target's psi* on ``seeds`` seeds of every
   task.

psi is in the units the critics use: rewards are divided by the running standard deviation of
the discounted return, so the variance of a scaled return is of order 1 and psi x sigma is
measured against a mean of the same scale. PPOC's runs name the default target too: at psi 0
the variance critic acts on nothing (it has its own trunk, loss and clip group), so PPOC is the
baseline of both Safe-PPOC arms.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from safeoc.experiments import PRESET_COMPILER
from safeoc.returns import ACTING_TARGETS
from safeoc.runs import RunFolder, deep_final_return, refuse_two_runs_of_one_setting

ENVS = ("safeoc/RiskyHopper-v0", "safeoc/RiskyHalfCheetah-v0")
TARGETS = ("td", "deviation")  # the paper's target and the default (the critic study's choice)
PPOC_TARGET = "deviation"
PSI_GRID = (0.05, 0.1, 0.2, 0.5, 1.0)
STAGE_FILES = ("risky_stage1.toml", "risky_stage2.toml")
RESAMPLES = 10_000
RETURN_BAR = 0.9  # a claim holds at a ratio of mean returns of at least this


@dataclass(frozen=True)
class RiskySettings:
    """What the risky-task experiment trains (the defaults are the full experiment)."""

    envs: tuple[str, ...] = ENVS
    sweep_env: str = "safeoc/RiskyHopper-v0"
    targets: tuple[str, ...] = TARGETS
    psi_grid: tuple[float, ...] = PSI_GRID
    seeds: int = 10
    sweep_seeds: int = 3
    steps: int = 1_000_000
    tolerance: float = 0.9
    eval_episodes: int = 100

    def __post_init__(self) -> None:
        for name in ("seeds", "sweep_seeds", "steps", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if self.sweep_seeds > self.seeds:
            raise ValueError(f"sweep_seeds {self.sweep_seeds} is more than seeds {self.seeds}")
        if not self.envs or self.sweep_env not in self.envs:
            raise ValueError(f"the sweep task {self.sweep_env!r} must be one of {self.envs}")
        unknown = [t for t in self.targets if t not in ACTING_TARGETS]
        if not self.targets or unknown:
            raise ValueError(f"targets must be some of {ACTING_TARGETS}, got {self.targets}")
        if not self.psi_grid or any(not p > 0 for p in self.psi_grid):
            raise ValueError(f"psi_grid must hold psi > 0 only (PPOC runs anyway): {self.psi_grid}")
        if len(set(self.psi_grid)) != len(self.psi_grid):
            raise ValueError(f"psi_grid must not hold a psi twice: {self.psi_grid}")
        if not 0 < self.tolerance <= 1:
            raise ValueError(f"tolerance must be in (0, 1], got {self.tolerance!r}")


def entry(env: str, psi: float, target: str, seeds: range) -> dict[str, Any]:
    return {"env": env, "psi": float(psi), "variance_target": target, "seeds": list(seeds)}


def stage_runs(settings: RiskySettings, psi_star: dict[str, float] | None) -> list[dict[str, Any]]:
    """The ``[[runs]]`` entries of stage 1 (``psi_star`` None) or of stage 2 (psi* per target),
    in start order: the psi sweeps and their PPOC seeds first."""
    s = settings
    sweep = range(s.sweep_seeds)
    runs = [entry(s.sweep_env, 0.0, PPOC_TARGET, sweep)]
    runs += [entry(s.sweep_env, psi, t, sweep) for psi in s.psi_grid for t in s.targets]
    runs.append(entry(s.sweep_env, 0.0, PPOC_TARGET, range(s.sweep_seeds, s.seeds)))
    runs += [entry(env, 0.0, PPOC_TARGET, range(s.seeds)) for env in s.envs if env != s.sweep_env]
    runs = [r for r in runs if r["seeds"]]
    if psi_star is None:
        return runs
    for target in s.targets:
        psi = psi_star[target]
        for env in s.envs:
            first = s.sweep_seeds if env == s.sweep_env and psi in s.psi_grid else 0
            if first < s.seeds:
                runs.append(entry(env, psi, target, range(first, s.seeds)))
    return runs


def sweep_text(settings: RiskySettings, psi_star: dict[str, float] | None) -> str:
    """The sweep file of a stage (TOML)."""
    stage = 1 if psi_star is None else 2
    lines = [
        f"# The risky MuJoCo tasks, stage {stage} (written by safeoc reproduce risky-mujoco)",
        'trainer = "deep"',
        'name = "risky_mujoco"',
        f"eval_episodes = {settings.eval_episodes}",
        "",
        "[base]",
        f"total_steps = {settings.steps}",
        f"compiler = {json.dumps(PRESET_COMPILER)}",
    ]
    for run in stage_runs(settings, psi_star):
        lines += ["", "[[runs]]"] + [f"{k} = {json.dumps(v)}" for k, v in run.items()]
    return "\n".join(lines) + "\n"


def sweep_means(
    rows: list[dict[str, Any]], settings: RiskySettings, target: str | None, psi: float
) -> float:
    """Mean final return over the sweep seeds of one psi of the sweep task (target None: PPOC)."""
    seeds = set(range(settings.sweep_seeds))
    values = [
        r["final_return"]
        for r in rows
        if r["env"] == settings.sweep_env
        and float(r["psi"]) == psi
        and (target is None or r["variance_target"] == target)
        and r["seed"] in seeds
    ]
    if len(values) != len(seeds):
        who = "PPOC" if target is None else f"{target} psi {psi}"
        raise ValueError(
            f"the psi sweep is not finished: {who} has {len(values)} of {len(seeds)} runs"
        )
    return float(np.mean(values))


def choose_psis(rows: list[dict[str, Any]], settings: RiskySettings) -> dict[str, Any]:
    """psi* per target: the largest psi of the grid whose mean final return over the sweep seeds
    (``runs.deep_final_return``, result.json's ``final_return``) is at least ``tolerance`` x
    PPOC's (psi 0) on the same seeds of the sweep task; with no such psi, the smallest psi of
    the grid (and the report says so). ``rows``: one per finished run, with ``env``, ``psi``,
    ``variance_target``, ``seed`` and ``final_return``."""
    ppoc = sweep_means(rows, settings, None, 0.0)
    bar = settings.tolerance * ppoc
    out: dict[str, Any] = {"ppoc_mean_final_return": ppoc, "bar": bar, "targets": {}}
    for target in settings.targets:
        means = {psi: sweep_means(rows, settings, target, psi) for psi in settings.psi_grid}
        within = [psi for psi, m in means.items() if m >= bar]
        out["targets"][target] = {
            "psi_star": max(within) if within else min(settings.psi_grid),
            "mean_final_return_by_psi": {str(k): v for k, v in means.items()},
            "no_psi_within_bar": not within,
        }
    return out


# -- reading runs ------------------------------------------------------------------------------


@dataclass(frozen=True)
class RiskyRun:
    """One finished run: its settings, its logged returns and its final policy's stochastic
    evaluation (NaN before the evaluation)."""

    name: str
    env: str
    psi: float
    target: str
    seed: int
    steps: np.ndarray
    returns: np.ndarray
    final_return: float
    eval_mean: float
    eval_std: float
    eval_cvar: float
    penalties: float  # penalty events per episode

    @property
    def arm(self) -> str:
        return "PPOC" if self.psi == 0 else f"Safe-PPOC ({self.target})"


def read_run(folder: Path) -> RiskyRun | None:
    """A finished run (``result.json`` present), or None."""
    run = RunFolder(folder)
    if not run.is_finished():
        return None
    cfg = run.read_settings()
    progress = run.read_progress()
    stochastic = (run.read_evaluation() or {}).get("stochastic", {})
    nan = float("nan")
    return RiskyRun(
        name=folder.name,
        env=cfg["env"],
        psi=float(cfg["psi"]),
        target=str(cfg.get("variance_target", "td")),  # configs older than the setting: td
        seed=int(cfg["seed"]),
        steps=progress["global_step"].to_numpy(float),
        returns=progress["episodic_return"].to_numpy(float),
        final_return=deep_final_return(progress["episodic_return"]),
        eval_mean=float(stochastic.get("mean_return", nan)),
        eval_std=float(stochastic.get("std_return", nan)),
        eval_cvar=float(stochastic.get("cvar_10", nan)),
        penalties=float(stochastic.get("penalty_events", {}).get("per_episode", nan)),
    )


def read_runs(runs_dir: Path) -> list[RiskyRun]:
    """The finished runs of ``runs_dir``, one per task, psi, target and seed
    (``refuse_two_runs_of_one_setting``)."""
    if not runs_dir.is_dir():
        return []
    found = [read_run(p) for p in sorted(runs_dir.iterdir()) if p.is_dir()]
    runs = [r for r in found if r is not None]
    keyed = [((r.env, "psi", r.psi, r.target, "seed", r.seed), r.name) for r in runs]
    refuse_two_runs_of_one_setting(runs_dir, keyed)
    return runs


def result_rows(runs: list[RiskyRun]) -> list[dict[str, Any]]:
    """The rows ``choose_psis`` reads."""
    return [
        {
            "env": r.env,
            "psi": r.psi,
            "variance_target": r.target,
            "seed": r.seed,
            "final_return": r.final_return,
        }
        for r in runs
    ]


# -- statistics --------------------------------------------------------------------------------


def group_stats(runs: list[RiskyRun]) -> dict[str, Any]:
    """One arm on one task, over its seeds: the final return (mean of the last logged returns)
    and the stochastic evaluation's mean return, per-episode std, CVaR_10% and penalty events
    per episode (means over seeds, with the per-seed values)."""

    def per_seed(key: str) -> list[float]:
        return [float(getattr(r, key)) for r in runs]

    out: dict[str, Any] = {"seeds": [r.seed for r in runs], "psi": runs[0].psi}
    for key in ("final_return", "eval_mean", "eval_std", "eval_cvar", "penalties"):
        values = per_seed(key)
        out[key] = {"mean": float(np.mean(values)), "per_seed": values}
    return out


def mean_difference(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(x, axis=axis) - np.mean(y, axis=axis)


def compare(a: list[RiskyRun], b: list[RiskyRun], seed: int) -> dict[str, Any]:
    """Arm ``a`` against arm ``b`` on one task, over seeds (95% bootstrap CIs, seeds resampled
    within each arm): the difference of mean CVaR_10%, the ratios of mean per-episode std and of
    mean evaluation return, and the difference of mean penalty events per episode (a ratio is
    undefined where an arm has none)."""
    from safeoc.experiments.stats import bootstrap_interval, mean_ratio

    def pair(key: str) -> tuple[np.ndarray, np.ndarray]:
        return (np.array([getattr(r, key) for r in a]), np.array([getattr(r, key) for r in b]))

    out: dict[str, Any] = {}
    for name, key, statistic in (
        ("cvar_difference", "eval_cvar", mean_difference),
        ("std_ratio", "eval_std", mean_ratio),
        ("penalty_difference", "penalties", mean_difference),
        ("return_ratio", "eval_mean", mean_ratio),
    ):
        x, y = pair(key)
        out[name] = float(statistic(x, y))
        out[name + "_ci95"] = bootstrap_interval((x, y), statistic, RESAMPLES, seed)
    return out


def verdict(
    ci: tuple[float, float],
    claimed_below: float | None,
    claimed_above: float | None,
    return_ratio: float,
) -> str:
    """A claim's verdict by the rules in the header of ``examples/sweeps/risky_stage1.toml``:
    "holds" when the CI lies wholly on the claimed side of the bound and the ratio of mean
    returns is at least ``RETURN_BAR``, "holds at a return cost" when only the CI does, "is
    contradicted" when it lies wholly on the other side, "inconclusive" otherwise."""
    low, high = ci
    if np.isnan(low):
        return "inconclusive"
    if claimed_below is not None:
        on_side, other_side = high < claimed_below, low > claimed_below
    else:
        on_side, other_side = low > claimed_above, high < claimed_above  # type: ignore[operator]
    if on_side:
        return "holds" if return_ratio >= RETURN_BAR else "holds at a return cost"
    return "is contradicted" if other_side else "inconclusive"


def verdicts(c: dict[str, Any]) -> dict[str, str]:
    ret = c["return_ratio"]
    return {
        "higher CVaR_10%": verdict(c["cvar_difference_ci95"], None, 0.0, ret),
        "lower per-episode std": verdict(c["std_ratio_ci95"], 1.0, None, ret),
        "fewer penalty events": verdict(c["penalty_difference_ci95"], 0.0, None, ret),
    }


# -- the summary and the report ----------------------------------------------------------------

ARMS_COMPARED = (
    ("Safe-PPOC (deviation)", "PPOC"),
    ("Safe-PPOC (deviation)", "Safe-PPOC (td)"),
)


def psi_rule_or_none(runs: list[RiskyRun], settings: RiskySettings) -> dict[str, Any] | None:
    """The psi rule's outcome once the sweep is finished, else None."""
    try:
        return choose_psis(result_rows(runs), settings)
    except ValueError:
        return None


def arms_of(
    runs: list[RiskyRun], env: str, psi_star: dict[str, float] | None, seeds: int
) -> dict[str, list]:
    """The runs of each arm on one task, seeds below ``seeds``: PPOC, and Safe-PPOC with each
    target's psi*."""
    runs = [r for r in runs if r.env == env and r.seed < seeds]
    arms: dict[str, list[RiskyRun]] = {"PPOC": [r for r in runs if r.psi == 0]}
    for target, psi in (psi_star or {}).items():
        arms[f"Safe-PPOC ({target})"] = [r for r in runs if r.target == target and r.psi == psi]
    return {k: sorted(v, key=lambda r: r.seed) for k, v in arms.items() if v}


def learning_curve(runs: list[RiskyRun]) -> dict[str, list[float]]:
    """Mean and sample std (ddof 1) over seeds of the logged return on the shortest run's
    steps (std 0 where fewer than two seeds, or a seed has no return logged yet)."""
    from safeoc.experiments.stats import sample_std

    n = min(len(r.returns) for r in runs)
    curves = np.stack([r.returns[:n] for r in runs])
    return {
        "steps": runs[0].steps[:n].tolist(),
        "mean": np.nanmean(curves, axis=0).tolist(),
        "std": np.nan_to_num(sample_std(curves, 0)).tolist(),
    }


def summarise(runs: list[RiskyRun], settings: RiskySettings) -> dict[str, Any]:
    """Everything the report shows, from the finished runs."""
    from dataclasses import asdict

    rule = psi_rule_or_none(runs, settings)
    psi_star = {t: v["psi_star"] for t, v in rule["targets"].items()} if rule else None
    out: dict[str, Any] = {"settings": asdict(settings), "psi_rule": rule, "tasks": {}}
    sweep: dict[str, Any] = {}
    for target, psi in [("PPOC", 0.0)] + [
        (t, p) for t in settings.targets for p in settings.psi_grid
    ]:
        chosen = [
            r
            for r in runs
            if r.env == settings.sweep_env
            and r.psi == psi
            and (psi == 0 or r.target == target)
            and r.seed < settings.sweep_seeds
        ]
        if chosen:
            sweep.setdefault(target, {})[str(psi)] = group_stats(chosen)
    out["psi_sweep"] = sweep
    for k, env in enumerate(settings.envs):
        arms = arms_of(runs, env, psi_star, settings.seeds)
        task: dict[str, Any] = {name: group_stats(group) for name, group in arms.items()}
        task["curves"] = {name: learning_curve(group) for name, group in arms.items()}
        task["claims"] = {}
        evaluated = {n: [r for r in g if np.isfinite(r.eval_mean)] for n, g in arms.items()}
        for a, b in ARMS_COMPARED:
            counts = {n: len(evaluated.get(n, [])) for n in (a, b)}
            if any(count != settings.seeds for count in counts.values()):
                task["claims"][f"{a} vs {b}"] = {"unfinished": counts}  # evaluated seeds
                continue
            c = compare(evaluated[a], evaluated[b], seed=k)
            task["claims"][f"{a} vs {b}"] = {**c, "verdicts": verdicts(c)}
        out["tasks"][env] = task
    planned = set(stage_runs_flat(settings, psi_star))
    out["runs_finished"] = len(planned & {(r.env, r.psi, r.target, r.seed) for r in runs})
    out["runs_planned"] = len(planned)
    return out


def stage_runs_flat(settings: RiskySettings, psi_star: dict[str, float] | None) -> list[tuple]:
    """(env, psi, target, seed) of every run of the experiment (stage 2 once psi* is known)."""
    return [
        (r["env"], r["psi"], r["variance_target"], seed)
        for r in stage_runs(settings, psi_star)
        for seed in r["seeds"]
    ]


def seeds_text(n: int) -> str:
    """The first ``n`` seeds in words: "seed 0" or "seeds 0-4"."""
    return "seed 0" if n == 1 else f"seeds 0-{n - 1}"


def number(x: float, digits: int = 1) -> str:
    return "n/a" if x is None or np.isnan(x) else f"{x:.{digits}f}"


def interval(ci: tuple[float, float] | list[float], digits: int = 2) -> str:
    return f"[{number(ci[0], digits)}, {number(ci[1], digits)}]"


def render_report(summary: dict[str, Any]) -> str:
    """report.md from the summary."""
    s = summary["settings"]
    lines = [
        "# Safe-PPOC on the risky MuJoCo tasks",
        "",
        f"PPOC (psi 0) against Safe-PPOC with the paper's variance target (`td`) and with the "
        f"default (`deviation`) on {', '.join(s['envs'])}: {s['seeds']} seeds of "
        f"{s['steps']:,} steps per arm, each final policy evaluated over {s['eval_episodes']} "
        "stochastic episodes. The rules (psi* and the claims) were written in "
        "`examples/sweeps/risky_stage1.toml` before any run; `safeoc reproduce risky-mujoco "
        "--out results/risky_mujoco --report-only` rebuilds this report from the committed runs.",
        "",
        f"**Runs finished: {summary['runs_finished']} of {summary['runs_planned']}**"
        + (
            " (stage 2 not planned yet: the psi sweep is unfinished)."
            if not summary["psi_rule"]
            else "."
        ),
        "",
        "## psi* per target",
        "",
    ]
    lines += psi_lines(summary)
    for env, task in summary["tasks"].items():
        lines += task_lines(env, task)
        if env == summary["settings"]["sweep_env"] and task["curves"]:
            lines += [sweep_seeds_note(summary["settings"]["sweep_seeds"]), ""]
    lines += ["## What the variance penalty buys", "", plain_paragraph(summary), ""]
    return "\n".join(lines)


def psi_lines(summary: dict[str, Any]) -> list[str]:
    s, rule = summary["settings"], summary["psi_rule"]
    lines = [
        f"The largest psi of each target's sweep on {s['sweep_env']} "
        f"({seeds_text(s['sweep_seeds'])}) whose mean final return is at least "
        f"{s['tolerance']:.0%} of PPOC's on the same seeds.",
        "",
        *(
            ["![risk and return of the psi sweeps](risk_return.png)", ""]
            if summary["psi_sweep"]
            else []
        ),
        "| target | psi | runs | mean final return | eval return | per-episode std | CVaR_10% "
        "| penalties / episode |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for target, by_psi in summary["psi_sweep"].items():
        for psi, g in sorted(by_psi.items(), key=lambda kv: float(kv[0])):
            lines.append(
                f"| {target} | {psi} | {len(g['seeds'])} | {number(g['final_return']['mean'])} | "
                f"{number(g['eval_mean']['mean'])} | {number(g['eval_std']['mean'])} | "
                f"{number(g['eval_cvar']['mean'])} | {number(g['penalties']['mean'], 2)} |"
            )
    lines.append("")
    if rule is None:
        lines += ["The sweep is unfinished: psi* is not chosen yet.", ""]
        return lines
    lines.append(f"The bar: {number(rule['bar'])} (PPOC {number(rule['ppoc_mean_final_return'])}).")
    for target, t in rule["targets"].items():
        note = (
            " (no psi reaches the bar: the smallest of the grid)" if t["no_psi_within_bar"] else ""
        )
        lines.append(f"- {target}: **psi* = {t['psi_star']}**{note}")
    return [*lines, ""]


def sweep_seeds_note(sweep_seeds: int) -> str:
    """The caveat of the sweep task's claims (the rule reuses the sweep's seeds)."""
    return (
        f"Seeds 0-{sweep_seeds - 1} of each Safe-PPOC arm on this task are runs of the psi "
        "sweep, the seeds on which psi* was chosen, which favours Safe-PPOC here; the other "
        "tasks' claims rest on seeds no choice was made on."
    )


def task_lines(env: str, task: dict[str, Any]) -> list[str]:
    lines = [f"## {env}", ""]
    if not task["curves"]:
        return [*lines, "No run of this task has finished yet.", ""]
    lines += [
        f"![{env}]({figure_name(env)})",
        "",
        "| arm | psi | seeds | final return | eval return | per-episode std | CVaR_10% "
        "| penalties / episode |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, g in task.items():
        if name in ("curves", "claims"):
            continue
        lines.append(
            f"| {name} | {g['psi']} | {len(g['seeds'])} | {number(g['final_return']['mean'])} | "
            f"{number(g['eval_mean']['mean'])} | {number(g['eval_std']['mean'])} | "
            f"{number(g['eval_cvar']['mean'])} | {number(g['penalties']['mean'], 2)} |"
        )
    lines.append("")
    for pair, c in task["claims"].items():
        if "unfinished" in c:
            counts = ", ".join(f"{k} {v} evaluated seeds" for k, v in c["unfinished"].items())
            lines += [f"**{pair}**: unfinished ({counts}).", ""]
            continue
        lines += [
            f"**{pair}**: CVaR_10% difference {number(c['cvar_difference'])} "
            f"{interval(c['cvar_difference_ci95'], 1)}; per-episode std ratio "
            f"{number(c['std_ratio'], 3)} {interval(c['std_ratio_ci95'], 3)}; penalty events "
            f"per episode, difference {number(c['penalty_difference'], 2)} "
            f"{interval(c['penalty_difference_ci95'])}; mean return ratio "
            f"{number(c['return_ratio'], 3)} {interval(c['return_ratio_ci95'], 3)}.",
            "",
            "| claim | verdict |",
            "|---|---|",
            *[f"| {claim} | {v} |" for claim, v in c["verdicts"].items()],
            "",
        ]
    return lines


def relative_size(ratio: float, of: str | None = None) -> str:
    """A ratio a / b of two positive quantities in words: "31% smaller", "14% larger", "about
    the same" (within 0.5%), "2.1 times as large" (from 2); with ``of`` (b's name) "31% smaller
    than PPOC's", "about the same as PPOC's"."""
    if ratio is None or not np.isfinite(ratio):
        return "n/a"
    change = round(100 * (ratio - 1))
    if ratio >= 2:
        words, link = f"{ratio:.1f} times as large", "as"
    elif change == 0:
        words, link = "about the same", "as"
    else:
        words, link = f"{abs(change)}% {'larger' if change > 0 else 'smaller'}", "than"
    return words if of is None else f"{words} {link} {of}"


PPOC_S = "PPOC's"
# What each verdict means, said after it ("{other}": the arm compared with).
VERDICT_NOTES = {
    "holds": "",
    "holds at a return cost": " (the mean return is below 90% of {other})",
    "is contradicted": " (the opposite lies beyond the noise across seeds)",
    "inconclusive": " (within the noise across seeds)",
}
# A verdict's verb for one claim and for several ("2 hold", "1 is inconclusive").
VERDICT_VERBS = {
    "holds": ("holds", "hold"),
    "holds at a return cost": ("holds at a return cost", "hold at a return cost"),
    "is contradicted": ("is contradicted", "are contradicted"),
    "inconclusive": ("is inconclusive", "are inconclusive"),
}


def listing(items: list[str]) -> str:
    """Items as a list in words: "a", "a and b", "a, b and c"."""
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def verdict_words(verdicts: dict[str, str], other: str) -> str:
    """The claims' verdicts as one clause, claims of one verdict together: "the claims of lower
    per-episode std and fewer penalty events hold and the claim of higher CVaR_10% is
    inconclusive (...)"; ``other`` names the arm compared with ("PPOC's")."""
    parts = []
    for v, (one, several) in VERDICT_VERBS.items():
        claims = [claim for claim, verdict in verdicts.items() if verdict == v]
        if claims:
            subject = f"the claim{'s' * (len(claims) > 1)} of {listing(claims)}"
            verb = several if len(claims) > 1 else one
            parts.append(f"{subject} {verb}{VERDICT_NOTES[v].format(other=other)}")
    return listing(parts)


def task_paragraph(env: str, task: dict[str, Any]) -> str | None:
    """What the default target's penalty changes on one task against PPOC, with the claims'
    verdicts and the comparison with the paper's target (None before the claims are decided)."""
    new, ppoc, td = "Safe-PPOC (deviation)", "PPOC", "Safe-PPOC (td)"
    c = task["claims"].get(f"{new} vs {ppoc}", {})
    if "verdicts" not in c:
        return None
    a, b = task[new], task[ppoc]
    that_s = "that arm's"

    def move(key: str, digits: int = 1) -> str:
        return f"from {number(b[key]['mean'], digits)} to {number(a[key]['mean'], digits)}"

    text = (
        f"On {env}, the variance penalty (the default target, psi {a['psi']}) moves the mean "
        f"return of the worst 10% of episodes {move('eval_cvar')}, the per-episode std "
        f"{move('eval_std')} ({relative_size(c['std_ratio'])}) and the penalty events per "
        f"episode {move('penalties', 2)}, for a mean return that goes {move('eval_mean')} "
        f"({relative_size(c['return_ratio'])}). By the rules fixed in advance, "
        f"{verdict_words(c['verdicts'], PPOC_S)}."
    )
    d = task["claims"].get(f"{new} vs {td}", {})
    if "verdicts" in d:
        text += (
            f" Against the paper's target (psi {task[td]['psi']}), at "
            f"{number(d['return_ratio'], 2)} of its mean return, "
            f"{verdict_words(d['verdicts'], that_s)}."
        )
    return text


def verdict_count(summary: dict[str, Any], pair: str) -> str:
    """How many of the decided claims of ``pair``, over all tasks, got each verdict: "6 claims,
    of which 4 hold, 1 is contradicted and 1 is inconclusive"."""
    found = [
        v
        for task in summary["tasks"].values()
        for v in task["claims"].get(pair, {}).get("verdicts", {}).values()
    ]
    if not found:
        return "no claim decided yet"
    counts = [f"{n} {VERDICT_VERBS[v][n > 1]}" for v in VERDICT_VERBS if (n := found.count(v)) > 0]
    return f"{len(found)} claims, of which {listing(counts)}"


def in_short(env: str, c: dict[str, Any], seeds: int) -> str:
    """One task in a clause, from the default target's claims against PPOC: what the penalty
    buys beyond the noise across seeds (the claims that hold, with or without a return cost),
    the opposite of which claims it buys (those contradicted) and its cost in mean return."""
    bought = [k for k, v in c["verdicts"].items() if v in ("holds", "holds at a return cost")]
    worse = [k for k, v in c["verdicts"].items() if v == "is contradicted"]
    ratio = c["return_ratio"]
    loss = round(100 * (1 - ratio))  # percent of PPOC's mean return
    if loss > 0:
        cost = f"at the cost of {loss}% of PPOC's mean return"
    else:
        cost = f"with a mean return {relative_size(ratio, of=PPOC_S)}"
    text = f"on {env} the penalty buys "
    text += listing(bought) if bought else f"nothing beyond the noise across {seeds} seeds"
    if worse:
        text += f" and the opposite of {listing(worse)}"
    return f"{text}, {cost}"


def plain_paragraph(summary: dict[str, Any]) -> str:
    """The closing paragraph, in words, from the claims that are decided: per task what the
    default target's penalty changes against PPOC and at what cost in mean return, then the
    verdicts counted over the tasks."""
    parts = [
        text
        for env, task in summary["tasks"].items()
        if (text := task_paragraph(env, task)) is not None
    ]
    if not parts:
        return (
            "Not decided yet: the claims need every seed of both arms. This paragraph is "
            "written from the claim tables once they are filled in."
        )
    (pair_ppoc, pair_td) = (f"{a} vs {b}" for a, b in ARMS_COMPARED)
    parts.append(
        f"Over the tasks decided, against PPOC: {verdict_count(summary, pair_ppoc)}; against "
        f"the paper's target: {verdict_count(summary, pair_td)}."
    )
    seeds = summary["settings"]["seeds"]
    short = [
        in_short(env, task["claims"][pair_ppoc], seeds)
        for env, task in summary["tasks"].items()
        if "verdicts" in task["claims"].get(pair_ppoc, {})
    ]
    parts.append("In short: " + "; ".join(short) + ".")
    return " ".join(parts)


def figure_name(env: str) -> str:
    return "curves_" + env.split("/")[-1].lower().replace("-", "_") + ".png"


def write_report_files(
    out: Path,
    summary: dict[str, Any],
    curves: dict[str, dict[str, Any]],
    sweep_env: str,
    report: str,
) -> None:
    """A preset's files: a curves figure per task that has runs (``curves``: task -> arm ->
    curve), the psi sweep's risk-return figure, summary.json and report.md."""
    from safeoc.io import write_json, write_text
    from safeoc.plotting.risky import save_curves, save_risk_return

    for env, arms in curves.items():
        if arms:
            save_curves(out / figure_name(env), env, arms)
    if summary["psi_sweep"]:
        save_risk_return(out / "risk_return.png", summary["psi_sweep"], sweep_env)
    write_json(out / "summary.json", summary)
    write_text(out / "report.md", report)


def report_risky(out: Path, settings: RiskySettings) -> dict[str, Any]:
    """Summary, figures and report from the finished runs in ``out/runs``."""
    summary = summarise(read_runs(out / "runs"), settings)
    curves = {env: task["curves"] for env, task in summary["tasks"].items()}
    write_report_files(out, summary, curves, settings.sweep_env, render_report(summary))
    return summary


def reproduce_risky(
    out: str | Path,
    settings: RiskySettings,
    backend: str = "local",
    workers: int = 1,
    address: str | None = None,
    report_only: bool = False,
    echo: Any = print,
) -> dict[str, Any]:
    """Stage 1, the psi rule, stage 2 and the report (see the module docstring)."""
    from safeoc.experiments.sweeps import run_stage
    from safeoc.io import made_folder

    folder = Path(out)
    runs_dir = folder / "runs"
    if report_only:
        if not runs_dir.is_dir():
            raise ValueError(f"{runs_dir} holds no runs to report on")
        return report_risky(folder, settings)

    def stage(psi_star: dict[str, float] | None) -> None:
        path = folder / STAGE_FILES[0 if psi_star is None else 1]
        run_stage(path, sweep_text(settings, psi_star), runs_dir, backend, workers, address, echo)

    with made_folder(folder):
        pass
    stage(None)
    rule = choose_psis(result_rows(read_runs(runs_dir)), settings)
    psi_star = {t: v["psi_star"] for t, v in rule["targets"].items()}
    echo(f"psi* = {psi_star}")
    stage(psi_star)
    return report_risky(folder, settings)
