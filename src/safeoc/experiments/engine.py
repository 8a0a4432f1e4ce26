"""One engine for pre-registered deep experiments: an experiment is a TOML file.

A file (``src/safeoc/experiments/NAME.toml``, or any path) states everything fixed before a
run: the tasks, the arms (trainer settings over ``[base]``), the seeds, the rules that connect
the stages (a tuning of named settings; psi* of each swept arm), the comparisons and claims
with their verdict rules, the oracle's checks, the figures and the report's prose.
``safeoc reproduce NAME`` runs it stage by stage through the sweep runner
(``experiments/sweeps.py``: finished runs skipped, unfinished ones resumed, locally or on Ray):

0. the tuning, if any, into ``OUT/tuning``; its choice is written into every later run;
1. every run that no psi* decides: the psi sweep of each swept arm and the arms with a fixed
   psi, into ``OUT/runs``;
2. psi* of each swept arm by the rule (``choose_psi``), then the swept arms' main runs;
3. the oracle's checks of the named runs (``experiments/arm_check.py``);
4. ``OUT/summary.json``, ``OUT/report.md`` and the figures, from the run folders alone:
   ``--report-only`` rebuilds them from committed runs.

Reading a file checks every field and builds every stage's sweep file, so a bad setting stops
the command before anything trains. docs/experiments.md documents the format.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomllib
from scipy import stats

from safeoc.experiments import aggregates, arm_check
from safeoc.experiments.arm_check import number
from safeoc.experiments.stats import (
    bootstrap_interval,
    iqm,
    iqm_stat,
    mean_ratio,
    mean_stat,
    sample_std,
    std_ratio,
)
from safeoc.io import check_own_output, made_folder, read_json, write_json, write_text
from safeoc.runs import FINAL_UPDATES, RunFolder, deep_final_return

FILES = Path(__file__).parent  # the experiments that ship with safeoc: NAME.toml
SWEEP_SEED = 100  # the bootstrap seed of the psi sweep's groups (a task's: its index)
Echo = Callable[[str], None]


class ExperimentError(ValueError):
    """A bad experiment file or name (its message names the file and the value)."""


# -- what a run measures -----------------------------------------------------------------------


def tail(values: np.ndarray) -> np.ndarray:
    return values[-FINAL_UPDATES:]


def logged_mean(values: np.ndarray) -> float:
    """The mean of the logged (not NaN) values; NaN where none is."""
    logged = values[~np.isnan(values)]
    return float(logged.mean()) if logged.size else math.nan


def column(progress: Any, key: str) -> np.ndarray:
    if key in progress:
        return progress[key].to_numpy(float)
    return np.full(len(progress), np.nan)


def filed(file: str, key: str, within: str | None = None) -> Callable[[dict[str, Any]], float]:
    """A metric read from one of a run's files (``eval``: the stochastic evaluation; ``exact``:
    the exact one): ``key``, inside ``within`` where given; NaN where the file lacks it."""

    def read(r: dict[str, Any]) -> float:
        table = r[file].get(within, {}) if within else r[file]
        return float(table.get(key, math.nan))

    return read


# Each metric: (label in tables, how a finished run's files give it). NaN where a run lacks it.
RUN_METRICS: dict[str, tuple[str, Callable[[dict[str, Any]], float]]] = {
    "final_return": (
        "final return",
        lambda r: deep_final_return(r["progress"]["episodic_return"]),
    ),
    "within_run_std": (
        f"within-run std (last {FINAL_UPDATES})",
        lambda r: float(np.nanstd(tail(column(r["progress"], "episodic_return")), ddof=1)),
    ),
    "psi_adv_ratio_last": (
        f"std(psi A_sigma) / std(A_Q), last {FINAL_UPDATES} updates",
        lambda r: logged_mean(tail(column(r["progress"], "psi_adv_ratio"))),
    ),
    "psi_adv_ratio_all": (
        "std(psi A_sigma) / std(A_Q), all updates",
        lambda r: logged_mean(column(r["progress"], "psi_adv_ratio")),
    ),
    "eval_mean": ("eval return", filed("eval", "mean_return")),
    "eval_std": ("per-episode std", filed("eval", "std_return")),
    "eval_cvar": ("CVaR_10%", filed("eval", "cvar_10")),
    "penalties": ("penalties / episode", filed("eval", "per_episode", "penalty_events")),
    "eval_discounted_mean": ("eval discounted return", filed("eval", "discounted_mean")),
    "eval_discounted_variance": (
        "eval variance of the discounted return",
        filed("eval", "discounted_var"),
    ),
    "eval_frozen_steps": (
        "eval steps in the frozen patch / episode",
        filed("eval", "frozen_steps_per_episode"),
    ),
    # From ``safeoc evaluate RUN --exact`` (an experiment with ``exact = true``):
    "exact_mean": ("exact mean return", filed("exact", "mean_return")),
    "exact_variance": ("exact variance of return", filed("exact", "variance_of_return")),
    "frozen_steps": (
        "steps in the frozen patch / episode",
        filed("exact", "frozen_steps_per_episode"),
    ),
    "q_error": ("Q's exact relative error", filed("exact", "q", "critic_relative_error")),
    "sigma_error": (
        "sigma's exact relative error",
        lambda r: filed("exact", r["exact"].get("variance_head", ""), "critic_relative_error")(r),
    ),
}

# A table column "metric:statistic": the statistic of a group (its label after the metric's).
COLUMN_STATS = {
    "mean": "",
    "mean_ci": ": mean [95% CI]",
    "iqm_ci": ": IQM [95% CI]",
    "seed_std": ": std over seeds",
    "per_seed": ": per seed",
}

# Each comparison statistic of arm a's values x against arm b's y: (function, has a CI).
STATISTICS: dict[str, tuple[Callable[..., Any], bool]] = {
    "mean_ratio": (mean_ratio, True),
    "mean_difference": (lambda x, y, axis=-1: np.mean(x, axis) - np.mean(y, axis), True),
    "std_ratio": (std_ratio, True),
    "brown_forsythe_p": (lambda x, y: stats.levene(x, y, center="median").pvalue, False),
    "first_mean": (lambda x, y, axis=-1: np.mean(x, axis), True),  # arm a's own mean
}


# -- the verdict rules -------------------------------------------------------------------------


@dataclass(frozen=True)
class Claim:
    """A claim about a comparison: its value lies ``side`` ("below" or "above") ``bound``,
    decided by the verdict rule ``rule`` (``VERDICTS``)."""

    name: str
    comparison: str
    side: str
    bound: float
    rule: str
    test: str | None = None  # a p-value comparison that must be below 0.05 too
    return_comparison: str = "return_ratio"  # for "holds": the return condition's ratio
    return_bar: float = 0.9


def on_sides(ci: list[float], claim: Claim) -> tuple[bool, bool]:
    """Whether the CI lies wholly on the claimed side of the bound, or wholly on the other."""
    low, high = ci
    if claim.side == "below":
        return high < claim.bound, low > claim.bound
    return low > claim.bound, high < claim.bound


def holds_verdict(c: dict[str, Any], claim: Claim) -> str:
    """ "holds" when the CI lies wholly on the claimed side and the return ratio is at least
    ``return_bar``; "holds at a return cost" when only the CI does; "is contradicted" when the
    CI lies wholly on the other side; "inconclusive" otherwise (and for an undefined CI)."""
    ci = c[claim.comparison + "_ci95"]
    if np.isnan(ci[0]):
        return "inconclusive"
    on_side, other_side = on_sides(ci, claim)
    if on_side:
        return (
            "holds" if c[claim.return_comparison] >= claim.return_bar else "holds at a return cost"
        )
    return "is contradicted" if other_side else "inconclusive"


def reproduced_verdict(c: dict[str, Any], claim: Claim) -> str:
    """ "not reproduced" when the value itself is not on the claimed side; "reproduced" when the
    CI lies wholly on it (and the ``test``'s p-value is below 0.05, where named);
    "inconclusive" otherwise."""
    value = c[claim.comparison]
    beyond = value >= claim.bound if claim.side == "below" else value <= claim.bound
    if beyond:
        return "not reproduced"
    test_ok = claim.test is None or c[claim.test] < 0.05
    on_side, _ = on_sides(c[claim.comparison + "_ci95"], claim)
    return "reproduced" if on_side and test_ok else "inconclusive"


def comparable_verdict(c: dict[str, Any], claim: Claim) -> str:
    """ "reproduced" when the ratio is at least the bound and its CI reaches 1; "not
    reproduced" when the CI lies wholly below the bound; "inconclusive" otherwise."""
    value, (_, high) = c[claim.comparison], c[claim.comparison + "_ci95"]
    if value >= claim.bound and high >= 1:
        return "reproduced"
    return "not reproduced" if high < claim.bound else "inconclusive"


VERDICTS: dict[str, Callable[[dict[str, Any], Claim], str]] = {
    "holds": holds_verdict,
    "reproduced": reproduced_verdict,
    "comparable": comparable_verdict,
}
VERDICT_RULES = {
    "holds": "*holds* when its CI lies wholly on the claimed side and the ratio of mean "
    "returns is at least {bar}, *holds at a return cost* when only the CI does, *is "
    "contradicted* when the CI lies wholly on the other side, *inconclusive* otherwise",
    "reproduced": "*reproduced* when its CI lies wholly on the claimed side{test}, *not "
    "reproduced* when the value itself is not on it, *inconclusive* otherwise",
    "comparable": "*reproduced* when the ratio is at least {bound} and its CI reaches 1, *not "
    "reproduced* when the CI lies below {bound}, *inconclusive* otherwise",
}


# -- the experiment file -----------------------------------------------------------------------


@dataclass(frozen=True)
class Arm:
    """One arm: the settings it adds to ``[base]``, on ``seeds`` seeds of every task but those
    ``seeds_by_task`` names (psi omitted when the psi rule chooses it)."""

    name: str
    settings: dict[str, Any]
    seeds: int
    swept: bool
    seeds_by_task: tuple[tuple[str, int], ...] = ()

    def seeds_on(self, task: str) -> int:
        """The arm's seeds on ``task``: seeds 0 to this count minus one."""
        return dict(self.seeds_by_task).get(task, self.seeds)

    def seeds_text(self) -> str:
        """ "10" or "5 (45 on MinAtar/Breakout-v1)"."""
        more = ", ".join(f"{n} on {task}" for task, n in self.seeds_by_task)
        return f"{self.seeds} ({more})" if more else str(self.seeds)


@dataclass(frozen=True)
class PsiRule:
    """psi* of each swept arm: the largest psi of ``grid`` whose mean final return over seeds
    ``first_seed..first_seed+seeds-1`` of ``task`` is at least ``tolerance`` x the ``baseline``
    arm's on the same seeds; with none, the smallest psi of the grid. ``trained_with``: arms
    whose main runs were trained with another psi (and why), which the report states beside
    the rule's."""

    task: str
    seeds: int
    grid: tuple[float, ...]
    baseline: str
    tolerance: float
    trained_with: dict[str, float] = field(default_factory=dict)
    trained_with_why: str = ""
    first_seed: int = 0  # e.g. 100: tuning seeds apart from the comparison's

    @property
    def sweep_seeds(self) -> range:
        return range(self.first_seed, self.first_seed + self.seeds)


@dataclass(frozen=True)
class Tuning:
    """Named settings chosen on ``arm`` before every other run: the combination of ``grid``
    with the highest mean final return over ``seeds`` seeds of ``steps`` steps on ``task``; a
    tie goes to the combination nearer ``reference`` (in decades), then to smaller values."""

    task: str
    arm: str
    grid: dict[str, tuple[float, ...]]
    seeds: int
    steps: int
    reference: dict[str, float]


@dataclass(frozen=True)
class Check:
    """The oracle on seed 0 of each of ``arms`` on every task, filed in ``OUT/folder``."""

    arms: tuple[str, ...]
    states: int
    rollouts: int
    folder: str
    heading: str
    note: str


@dataclass(frozen=True)
class Study:
    """A critic study instead of claims: every run stopped at the first update at or after each
    step of ``check_at`` and its critics checked there by the Monte Carlo oracle (``states`` x
    ``rollouts``), trained in ``runs`` (scratch: the filed checks are the results)."""

    check_at: tuple[int, ...]
    states: int
    rollouts: int
    runs: str


@dataclass(frozen=True)
class Experiment:
    """An experiment file, checked (``load_experiment``)."""

    name: str
    title: str
    about: str
    path: Path
    tasks: tuple[str, ...]
    base: dict[str, Any]
    arms: dict[str, Arm]
    eval_episodes: int
    resamples: int
    columns: tuple[str, ...]
    comparisons: dict[str, tuple[str, str, str]]  # name -> (metric, statistic, label)
    pairs: tuple[tuple[str, str], ...]
    claims: tuple[Claim, ...]
    psi_rule: PsiRule | None
    tuning: Tuning | None
    checks: tuple[Check, ...]
    figures: dict[str, dict[str, Any]]
    notes: dict[str, str]  # task -> a caveat after its tables
    sections: tuple[str, ...]  # extra report sections (``SECTIONS``)
    stage_prefix: str
    study: Study | None
    data: dict[str, Any]  # the file as read (summary.json's "plan")

    @property
    def metrics(self) -> list[str]:
        """The metrics every group reports (a metric no run of a group has is left out)."""
        return list(RUN_METRICS)


TOP_KEYS = frozenset(
    [
        "name",
        "title",
        "about",
        "trainer",
        "tasks",
        "seeds",
        "eval_episodes",
        "resamples",
        "base",
        "arms",
        "columns",
        "comparisons",
        "pairs",
        "claims",
        "psi_rule",
        "tuning",
        "checks",
        "figures",
        "notes",
        "sections",
        "stage_prefix",
        "study",
        "exact",
        "pack_seeds",
    ]
)


def experiment_path(name: str) -> Path:
    """An experiment's file: ``name`` itself when it is a ``.toml`` path, else the shipped
    ``NAME.toml`` (``ExperimentError`` naming the known ones otherwise)."""
    if name.endswith(".toml"):
        path = Path(name)
        if not path.is_file():
            raise ExperimentError(f"no experiment file at {path}")
        return path
    path = FILES / f"{name}.toml"
    if not path.is_file():
        raise ExperimentError(f"no experiment {name!r}; known: {', '.join(experiment_names())}")
    return path


def experiment_names() -> list[str]:
    return sorted(p.stem for p in FILES.glob("*.toml"))


def need(table: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    """``table[key]``, checked to be of ``kind`` (``ExperimentError`` naming it otherwise)."""
    if key not in table:
        raise ExperimentError(f"{where}: {key!r} is missing")
    value = table[key]
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise ExperimentError(f"{where}: {key!r} has the wrong type: {value!r}")
    return value


def positive(table: dict[str, Any], key: str, where: str, default: int | None = None) -> int:
    if default is not None and key not in table:
        return default
    value = need(table, key, int, where)
    if value < 1:
        raise ExperimentError(f"{where}: {key} must be >= 1, got {value!r}")
    return value


def only_keys(table: dict[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ExperimentError(f"{where}: unknown keys {unknown} (allowed: {sorted(allowed)})")


def read_arm_seeds(table: dict[str, Any], seeds: int, tasks: list[str], spot: str) -> tuple:
    """An arm's ``seeds``: a count for every task, or a table task -> count (the tasks it does
    not name keep the experiment's ``seeds``); (count, ((task, count), ...))."""
    value = table.get("seeds", seeds)
    if not isinstance(value, dict):
        return positive(table, "seeds", spot, seeds), ()
    unknown = sorted(set(value) - set(tasks))
    if unknown:
        raise ExperimentError(f"{spot}: seeds names tasks {unknown} that are not in {tasks}")
    by_task = tuple((task, positive(value, task, f"{spot} seeds")) for task in value)
    return seeds, by_task


def read_arms(data: dict[str, Any], seeds: int, where: str) -> dict[str, Arm]:
    arms = {}
    tasks = data.get("tasks", [])
    for name, table in need(data, "arms", dict, where).items():
        spot = f"{where} [arms.{name!r}]"
        if not isinstance(table, dict):
            raise ExperimentError(f"{spot} must be a table")
        settings = {k: v for k, v in table.items() if k != "seeds"}
        count, by_task = read_arm_seeds(table, seeds, list(tasks), spot)
        arms[name] = Arm(name, settings, count, "psi" not in table, by_task)
    if not arms:
        raise ExperimentError(f"{where}: [arms] is empty")
    return arms


def read_psi_rule(data: dict[str, Any], exp_tasks: tuple[str, ...], where: str) -> PsiRule | None:
    table = data.get("psi_rule")
    if table is None:
        return None
    spot = f"{where} [psi_rule]"
    allowed = {"task", "seeds", "grid", "baseline", "tolerance", "trained_with", "trained_with_why"}
    allowed.add("first_seed")
    only_keys(table, allowed, spot)
    grid = tuple(float(p) for p in need(table, "grid", list, spot))
    if not grid or any(not p > 0 for p in grid) or len(set(grid)) != len(grid):
        raise ExperimentError(f"{spot}: grid must hold distinct psi > 0, got {list(grid)}")
    task = need(table, "task", str, spot)
    if task not in exp_tasks:
        raise ExperimentError(f"{spot}: task {task!r} is not one of the tasks {list(exp_tasks)}")
    tolerance = float(need(table, "tolerance", (int, float), spot))
    if not 0 < tolerance <= 1:
        raise ExperimentError(f"{spot}: tolerance must be in (0, 1], got {tolerance!r}")
    return PsiRule(
        task,
        positive(table, "seeds", spot),
        grid,
        need(table, "baseline", str, spot),
        tolerance,
        {k: float(v) for k, v in table.get("trained_with", {}).items()},
        str(table.get("trained_with_why", "")),
        first_seed(table, spot),
    )


def first_seed(table: dict[str, Any], spot: str) -> int:
    """The psi rule's first sweep seed: 0 (the main seeds' first) unless the table names one."""
    value = table.get("first_seed", 0)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ExperimentError(f"{spot}: first_seed must be an integer >= 0, got {value!r}")
    return value


def read_tuning(data: dict[str, Any], where: str) -> Tuning | None:
    table = data.get("tuning")
    if table is None:
        return None
    spot = f"{where} [tuning]"
    only_keys(table, {"task", "arm", "grid", "seeds", "steps", "reference"}, spot)
    grid = {k: tuple(float(v) for v in vs) for k, vs in need(table, "grid", dict, spot).items()}
    if not grid or any(not vs or min(vs) <= 0 for vs in grid.values()):
        raise ExperimentError(f"{spot}: grid must give each setting positive values: {grid}")
    reference = {k: float(v) for k, v in table.get("reference", {}).items()}
    if set(reference) - set(grid):
        raise ExperimentError(f"{spot}: reference names settings outside the grid: {reference}")
    return Tuning(
        need(table, "task", str, spot),
        need(table, "arm", str, spot),
        grid,
        positive(table, "seeds", spot),
        positive(table, "steps", spot),
        reference,
    )


def read_claims(data: dict[str, Any], comparisons: dict[str, Any], where: str) -> tuple:
    claims = []
    for k, table in enumerate(data.get("claims", [])):
        spot = f"{where} [[claims]] #{k + 1}"
        only_keys(table, {"name", "comparison", "below", "above", "rule", "test"}, spot)
        sides = [s for s in ("below", "above") if s in table]
        if len(sides) != 1:
            raise ExperimentError(f"{spot}: give exactly one of 'below' and 'above'")
        rule = need(table, "rule", str, spot)
        if rule not in VERDICTS:
            raise ExperimentError(f"{spot}: rule {rule!r} is not one of {sorted(VERDICTS)}")
        claim = Claim(
            need(table, "name", str, spot),
            need(table, "comparison", str, spot),
            sides[0],
            float(table[sides[0]]),
            rule,
            table.get("test"),
        )
        for name in (claim.comparison, claim.test) + (
            (claim.return_comparison,) * (rule == "holds")
        ):
            if name is not None and name not in comparisons:
                raise ExperimentError(f"{spot}: {name!r} is not a comparison of [comparisons]")
        claims.append(claim)
    return tuple(claims)


def read_comparisons(data: dict[str, Any], where: str) -> dict[str, tuple[str, str, str]]:
    out = {}
    for name, table in data.get("comparisons", {}).items():
        spot = f"{where} [comparisons.{name}]"
        only_keys(table, {"metric", "statistic", "label"}, spot)
        metric, statistic = need(table, "metric", str, spot), need(table, "statistic", str, spot)
        if metric not in RUN_METRICS:
            raise ExperimentError(f"{spot}: metric {metric!r} is not one of {list(RUN_METRICS)}")
        if statistic not in STATISTICS:
            raise ExperimentError(
                f"{spot}: statistic {statistic!r} is not one of {list(STATISTICS)}"
            )
        label = str(
            table.get("label", f"{statistic.replace('_', ' ')} of the {RUN_METRICS[metric][0]}")
        )
        out[name] = (metric, statistic, label)
    return out


def read_checks(data: dict[str, Any], arms: dict[str, Arm], where: str) -> tuple[Check, ...]:
    checks = []
    for k, table in enumerate(data.get("checks", [])):
        spot = f"{where} [[checks]] #{k + 1}"
        only_keys(table, {"arms", "states", "rollouts", "folder", "heading", "note"}, spot)
        names = tuple(need(table, "arms", list, spot))
        if not names or set(names) - set(arms):
            raise ExperimentError(f"{spot}: arms must name arms of [arms], got {list(names)}")
        counts = [positive(table, key, spot) for key in ("states", "rollouts")]
        if min(counts) < 2:
            raise ExperimentError(f"{spot}: states and rollouts must be >= 2, got {counts}")
        checks.append(
            Check(
                names,
                *counts,
                need(table, "folder", str, spot),
                str(table.get("heading", "")),
                str(table.get("note", "")),
            )
        )
    return tuple(checks)


def read_study(data: dict[str, Any], where: str) -> Study | None:
    table = data.get("study")
    if table is None:
        return None
    spot = f"{where} [study]"
    only_keys(table, {"check_at", "states", "rollouts", "runs"}, spot)
    steps = need(table, "check_at", list, spot)
    if not steps or not all(isinstance(x, int) and x > 0 for x in steps):
        raise ExperimentError(f"{spot}: check_at must be positive step counts, got {steps!r}")
    counts = [positive(table, key, spot) for key in ("states", "rollouts")]
    if min(counts) < 2:
        raise ExperimentError(f"{spot}: states and rollouts must be >= 2, got {counts}")
    return Study(tuple(steps), *counts, need(table, "runs", str, spot))


def load_experiment(name: str) -> Experiment:
    """Read and check an experiment (a shipped name or a path); every stage's sweep file is
    built and checked too (``check_stage_files``), so a setting no run accepts stops here."""
    path = experiment_path(name)
    where = str(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise ExperimentError(f"cannot read the experiment file {path} ({err})") from None
    only_keys(data, TOP_KEYS, where)
    if data.get("trainer", "deep") != "deep":
        raise ExperimentError(f"{where}: the engine runs the deep trainer, got {data['trainer']!r}")
    tasks = tuple(need(data, "tasks", list, where))
    seeds = positive(data, "seeds", where)
    arms = read_arms(data, seeds, where)
    comparisons = read_comparisons(data, where)
    pairs = tuple(tuple(p) for p in data.get("pairs", []))
    for pair in pairs:
        if len(pair) != 2 or set(pair) - set(arms):
            raise ExperimentError(f"{where}: a pair must name two arms of [arms], got {pair}")
    exp = Experiment(
        name=str(data.get("name", path.stem)),
        title=need(data, "title", str, where),
        about=str(data.get("about", "")).strip(),
        path=path,
        tasks=tasks,
        base=dict(data.get("base", {})),
        arms=arms,
        eval_episodes=int(data.get("eval_episodes", 0)),
        resamples=positive(data, "resamples", where, 10_000),
        columns=tuple(data.get("columns", [])),
        comparisons=comparisons,
        pairs=pairs,  # type: ignore[arg-type]
        claims=read_claims(data, comparisons, where),
        psi_rule=read_psi_rule(data, tasks, where),
        tuning=read_tuning(data, where),
        checks=read_checks(data, arms, where),
        figures=dict(data.get("figures", {})),
        notes=dict(data.get("notes", {})),
        sections=tuple(data.get("sections", [])),
        stage_prefix=str(data.get("stage_prefix", data.get("name", path.stem))),
        study=read_study(data, where),
        data=data,
    )
    check_consistency(exp, where)
    check_stage_files(exp)
    return exp


def check_consistency(exp: Experiment, where: str) -> None:
    """What no single table can check: swept arms need the rule, names point at arms, etc."""
    swept = [a.name for a in exp.arms.values() if a.swept]
    rule = exp.psi_rule
    if swept and rule is None:
        raise ExperimentError(f"{where}: arms {swept} have no psi and there is no [psi_rule]")
    if rule is not None:
        if rule.baseline not in exp.arms or exp.arms[rule.baseline].swept:
            raise ExperimentError(f"{where}: [psi_rule] baseline must be an arm with a psi")
        if set(rule.trained_with) - set(swept):
            raise ExperimentError(f"{where}: trained_with must name swept arms {swept}")
        main = min(exp.arms[a].seeds_on(rule.task) for a in [rule.baseline, *swept])
        if rule.first_seed == 0 and rule.seeds > main:
            raise ExperimentError(f"{where}: [psi_rule] seeds exceed an arm's seeds")
        if 0 < rule.first_seed < main:
            raise ExperimentError(
                f"{where}: [psi_rule] seeds from {rule.first_seed} overlap the main seeds 0-"
                f"{main - 1}: start them at 0 (psi* chosen on main seeds) or at {main} or later"
            )
    same = [
        f"{a.name} and {b.name}"
        for i, a in enumerate(exp.arms.values())
        for b in list(exp.arms.values())[i + 1 :]
        if a.settings == b.settings
    ]
    if same:
        raise ExperimentError(
            f"{where}: arms {'; '.join(same)} have the same settings: they would read the same runs"
        )
    if exp.tuning is not None and exp.tuning.arm not in exp.arms:
        raise ExperimentError(f"{where}: [tuning] arm {exp.tuning.arm!r} is not an arm")
    for col in exp.columns:
        metric, _, stat = col.partition(":")
        if metric not in RUN_METRICS or stat not in COLUMN_STATS:
            raise ExperimentError(
                f"{where}: column {col!r} must be METRIC:STAT with a metric of "
                f"{list(RUN_METRICS)} and a statistic of {list(COLUMN_STATS)}"
            )
    unknown = [s for s in exp.sections if s not in SECTIONS]
    unknown += [f for f in exp.figures if f not in FIGURES]
    if unknown:
        raise ExperimentError(f"{where}: unknown sections or figures {unknown}")
    if not isinstance(exp.data.get("exact", False), bool):
        raise ExperimentError(f"{where}: exact must be true or false, got {exp.data['exact']!r}")
    if exp.eval_episodes < 0:
        raise ExperimentError(f"{where}: eval_episodes must be >= 0, got {exp.eval_episodes}")


# -- the plan: which runs, in which stage ------------------------------------------------------


@dataclass(frozen=True)
class PlannedRun:
    """One run: its arm, task and seed, and its ``[[runs]]`` entry (the settings over the
    stage's ``[base]``)."""

    arm: str
    task: str
    psi: float
    seed: int
    entry: tuple[tuple[str, Any], ...]


def arm_entry(exp: Experiment, arm: str, task: str, psi: float | None) -> dict[str, Any]:
    settings = dict(exp.arms[arm].settings)
    if psi is not None:
        settings["psi"] = float(psi)
    return {"env": task, **settings}


def planned(exp: Experiment, psi_used: dict[str, float] | None) -> list[PlannedRun]:
    """Every run of stage 1 (``psi_used`` None) or of stage 2 (psi per swept arm), in start
    order: the psi sweep first, each run once."""
    order: list[tuple[str, str, float, range]] = []
    rule = exp.psi_rule
    if rule is not None:
        order.append((rule.baseline, rule.task, np.nan, rule.sweep_seeds))
        for psi in rule.grid:
            order += [
                (a.name, rule.task, psi, rule.sweep_seeds) for a in exp.arms.values() if a.swept
            ]
    for arm in exp.arms.values():
        if arm.swept and psi_used is None:
            continue
        psi = psi_used[arm.name] if arm.swept else np.nan  # type: ignore[index]
        order += [(arm.name, task, psi, range(arm.seeds_on(task))) for task in exp.tasks]
    runs, seen = [], set()
    for arm, task, psi, seeds in order:
        entry = arm_entry(exp, arm, task, None if np.isnan(psi) else psi)
        key = tuple(entry.items())
        for seed in seeds:
            if (key, seed) not in seen:
                seen.add((key, seed))
                runs.append(PlannedRun(arm, task, float(entry["psi"]), seed, key))
    return runs


def stage_base(exp: Experiment, tuned: dict[str, float] | None) -> dict[str, Any]:
    return {**exp.base, **(tuned or {})}


def toml_key(key: str) -> str:
    return key if key and all(c.isalnum() or c in "_-" for c in key) else json.dumps(key)


def toml_value(value: Any) -> str:
    """A setting as TOML: tables inline, lists item by item, the rest as JSON writes it."""
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{toml_key(k)} = {toml_value(v)}" for k, v in value.items()) + " }"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return json.dumps(value)


def toml_lines(table: dict[str, Any]) -> list[str]:
    return [f"{toml_key(k)} = {toml_value(v)}" for k, v in table.items()]


def stage_text(exp: Experiment, stage: int, runs: list[PlannedRun], base: dict[str, Any]) -> str:
    """A stage's sweep file (TOML): consecutive runs of one entry share a ``[[runs]]`` table."""
    lines = [
        f"# {exp.title}, stage {stage} (written by safeoc reproduce {exp.name})",
        'trainer = "deep"',
        f"name = {json.dumps(exp.name)}",
        f"eval_episodes = {exp.eval_episodes}",
        *(["exact_eval = true"] if exp.data.get("exact", False) else []),
        packing_line(exp),
        "",
        "[base]",
        *toml_lines(base),
    ]
    groups: list[tuple[tuple, list[int]]] = []
    for run in runs:
        if groups and groups[-1][0] == run.entry:
            groups[-1][1].append(run.seed)
        else:
            groups.append((run.entry, [run.seed]))
    for entry, seeds in groups:
        lines += ["", "[[runs]]", *toml_lines(dict(entry)), f"seeds = {seeds}"]
    return "\n".join(lines) + "\n"


def packing_line(exp: Experiment) -> str:
    """A stage's ``pack_seeds``: the experiment file's, else off, so that an experiment's runs
    are separate runs unless its file asks for seed batches."""
    return f"pack_seeds = {toml_value(exp.data.get('pack_seeds', False))}"


def tuning_base(exp: Experiment) -> dict[str, Any]:
    t = exp.tuning
    assert t is not None
    settings = arm_entry(exp, t.arm, t.task, None)
    return {"env": t.task, **exp.base, **settings, "total_steps": t.steps}


def tuning_text(exp: Experiment) -> str:
    t = exp.tuning
    assert t is not None
    return (
        "\n".join(
            [
                f"# {exp.title}, stage 0: the tuning (written by safeoc reproduce {exp.name})",
                'trainer = "deep"',
                f"name = {json.dumps(exp.name + '_tuning')}",
                f"seeds = {list(range(t.seeds))}",
                "eval_episodes = 0",
                packing_line(exp),
                "",
                "[base]",
                *toml_lines(tuning_base(exp)),
                "",
                "[grid]",
                *[f"{k} = {list(v)}" for k, v in t.grid.items()],
            ]
        )
        + "\n"
    )


def some_choice(exp: Experiment) -> tuple[dict[str, float] | None, dict[str, float] | None]:
    """A tuned choice and a psi per swept arm, the first of each grid (stand-ins to check the
    stage files before any run)."""
    tuned = {k: v[0] for k, v in exp.tuning.grid.items()} if exp.tuning else None
    swept = [a.name for a in exp.arms.values() if a.swept]
    psi = {a: exp.psi_rule.grid[0] for a in swept} if exp.psi_rule else {}
    return tuned, psi


def check_stage_files(exp: Experiment) -> None:
    """Build every stage's sweep file and check it as the sweep runner would (every run's
    configuration built), naming the experiment file in the error."""
    import tempfile

    from safeoc.experiments.sweeps import SweepError, load_sweep

    tuned, psi = some_choice(exp)
    texts = [tuning_text(exp)] if exp.tuning else []
    base = stage_base(exp, tuned)
    texts += [stage_text(exp, 1, planned(exp, None), base)]
    texts += [stage_text(exp, 2, planned(exp, psi), base)]
    with tempfile.TemporaryDirectory() as scratch:
        for k, text in enumerate(texts):
            path = Path(scratch) / f"stage{k}.toml"
            path.write_text(text)
            try:
                load_sweep(path, Path(scratch) / "runs")
            except SweepError as err:
                raise ExperimentError(
                    f"{exp.path}: {str(err).replace(str(path), 'a stage')}"
                ) from None


def run_folder(runs_dir: Path, base: dict[str, Any], entry: dict[str, Any], seed: int) -> Path:
    """The folder the sweep runner gives a run (``sweeps.run_name`` of its settings)."""
    from safeoc.experiments.sweeps import run_identity, run_name

    settings = {**entry, "seed": seed}
    return runs_dir / run_name(settings, run_identity("deep", {**base, **settings}))


# -- reading the runs --------------------------------------------------------------------------


def read_run(folder: Path, metrics: list[str]) -> dict[str, Any] | None:
    """A finished run's curve and metrics (``RUN_METRICS``), or None."""
    run = RunFolder(folder)
    if not run.is_finished():
        return None
    progress = run.read_progress()
    exact = folder / "eval_exact" / "exact.json"
    files = {
        "progress": progress,
        "eval": (run.read_evaluation() or {}).get("stochastic", {}),
        "exact": read_json(exact) if exact.is_file() else {},
    }
    return {
        "name": folder.name,
        "steps": column(progress, "global_step"),
        "returns": column(progress, "episodic_return"),
        **{m: RUN_METRICS[m][1](files) for m in metrics},
    }


class Runs:
    """The finished runs of an experiment's folder, read once each."""

    def __init__(self, exp: Experiment, out: Path, tuned: dict[str, float] | None) -> None:
        self.exp, self.dir, self.base = exp, out / "runs", stage_base(exp, tuned)
        self.cache: dict[Path, dict[str, Any] | None] = {}

    def read(self, folder: Path) -> dict[str, Any] | None:
        if folder not in self.cache:
            self.cache[folder] = read_run(folder, self.exp.metrics)
        return self.cache[folder]

    def group(self, arm: str, task: str, psi: float | None, seeds: range) -> list[dict[str, Any]]:
        """The finished runs of one arm on one task at ``psi`` (None: the arm's own), in seed
        order, with their seeds."""
        entry = arm_entry(self.exp, arm, task, psi)
        found = []
        for seed in seeds:
            run = self.read(run_folder(self.dir, self.base, entry, seed))
            if run is not None:
                found.append({**run, "seed": seed, "psi": float(entry["psi"])})
        return found


# -- the rules ---------------------------------------------------------------------------------


class Unfinished(ValueError):
    """A rule's inputs are not all finished yet."""


def mean_final_return(runs: list[dict[str, Any]], seeds: int, who: str) -> float:
    if len(runs) != seeds:
        raise Unfinished(f"the psi sweep is not finished: {who} has {len(runs)} of {seeds} runs")
    return float(np.mean([r["final_return"] for r in runs]))


def choose_psi(exp: Experiment, runs: Runs) -> dict[str, Any]:
    """psi* of each swept arm by ``exp.psi_rule`` (``Unfinished`` while its sweep is); each
    with the sweep's means, whether no psi reached the bar and, where the file says so, the psi
    its main runs were trained with."""
    rule = exp.psi_rule
    assert rule is not None
    seeds = rule.sweep_seeds
    baseline = runs.group(rule.baseline, rule.task, None, seeds)
    base_mean = mean_final_return(baseline, rule.seeds, rule.baseline)
    bar = psi_bar(base_mean, rule.tolerance)
    out: dict[str, Any] = {"baseline_mean_final_return": base_mean, "bar": bar, "arms": {}}
    for arm in (a for a in exp.arms.values() if a.swept):
        means = {
            psi: mean_final_return(
                runs.group(arm.name, rule.task, psi, seeds), rule.seeds, f"{arm.name} psi {psi}"
            )
            for psi in rule.grid
        }
        star, none_within = psi_star(means, bar)
        chosen: dict[str, Any] = {
            "psi_star": star,
            "mean_final_return_by_psi": {str(k): v for k, v in means.items()},
            "no_psi_within_bar": none_within,
        }
        if arm.name in rule.trained_with:
            chosen["trained_with"] = rule.trained_with[arm.name]
        out["arms"][arm.name] = chosen
    return out


def psi_bar(baseline_mean: float, tolerance: float) -> float:
    """The bar a psi's mean final return must reach: ``tolerance`` x the baseline's mean, i.e.
    the mean less (1 - tolerance) of its size, which for a negative mean lies below it."""
    return baseline_mean - (1 - tolerance) * abs(baseline_mean)


def psi_star(means: dict[float, float], bar: float) -> tuple[float, bool]:
    """The largest psi whose mean final return is at least ``bar``; with none, the smallest psi
    (and True: no psi reached the bar)."""
    within = [psi for psi, m in means.items() if m >= bar]
    return (max(within), False) if within else (min(means), True)


def psi_used(rule: dict[str, Any]) -> dict[str, float]:
    """The psi each swept arm's main runs use: the rule's psi*, or the one they were trained
    with where the file says so."""
    return {a: v.get("trained_with", v["psi_star"]) for a, v in rule["arms"].items()}


def decades_from(choice: dict[str, float], reference: dict[str, float]) -> float:
    return sum(abs(math.log10(choice[k] / r)) for k, r in reference.items())


def tuning_runs(exp: Experiment, out: Path) -> dict[tuple[float, ...], list[float]]:
    """The final returns of each finished combination's tuning runs, by combination."""
    import itertools

    t = exp.tuning
    assert t is not None
    base, found = tuning_base(exp), {}
    for combo in itertools.product(*t.grid.values()):
        entry = dict(zip(t.grid, combo, strict=True))
        returns = []
        for seed in range(t.seeds):
            run = read_run(run_folder(out / "tuning", base, entry, seed), ["final_return"])
            if run is not None:
                returns.append(run["final_return"])
        found[combo] = returns
    return found


def choose_tuning(exp: Experiment, out: Path) -> dict[str, Any]:
    """The tuned settings (``Tuning``'s rule; ``Unfinished`` while a combination misses a
    seed), with every combination's mean final return."""
    t = exp.tuning
    assert t is not None
    found = tuning_runs(exp, out)
    for combo, returns in found.items():
        if len(returns) != t.seeds:
            raise Unfinished(f"the tuning is not finished: {combo} has {len(returns)} of {t.seeds}")
    means = {combo: float(np.mean(v)) for combo, v in found.items()}

    def rank(combo: tuple[float, ...]) -> tuple[float, ...]:
        choice = dict(zip(t.grid, combo, strict=True))
        return (means[combo], -decades_from(choice, t.reference), *(-v for v in combo))

    best = max(means, key=rank)
    return {
        **dict(zip(t.grid, best, strict=True)),
        "mean_final_return": {" ".join(map(str, c)): m for c, m in means.items()},
    }


def tuned_settings(tuning: dict[str, Any] | None, exp: Experiment) -> dict[str, float] | None:
    return {k: tuning[k] for k in exp.tuning.grid} if tuning and exp.tuning else None


def or_none(rule: Callable[[], dict[str, Any]]) -> dict[str, Any] | None:
    try:
        return rule()
    except Unfinished:
        return None


# -- statistics --------------------------------------------------------------------------------


def group_stats(exp: Experiment, runs: list[dict[str, Any]], seed: int) -> dict[str, Any]:
    """One arm's runs on one task: per metric the values per seed, their mean and std over
    seeds (sample std; NaN for one seed), and for a metric a ``mean_ci``/``iqm_ci`` column
    shows, the mean's and the IQM's 95% bootstrap CIs (seeds resampled, seed ``seed``)."""
    out: dict[str, Any] = {"seeds": [r["seed"] for r in runs], "psi": runs[0]["psi"]}
    with_ci = {c.split(":")[0] for c in exp.columns if c.endswith("_ci")}
    for metric in exp.metrics:
        values = np.array([r[metric] for r in runs], dtype=float)
        if np.all(np.isnan(values)):
            continue
        g: dict[str, Any] = {
            "mean": float(np.mean(values)),
            "per_seed": values.tolist(),
            "seed_std": float(sample_std(values)) if len(values) > 1 else math.nan,
        }
        if metric in with_ci:
            g["mean_ci95"] = bootstrap_interval((values,), mean_stat, exp.resamples, seed)
            g["iqm"] = iqm(values)
            g["iqm_ci95"] = bootstrap_interval((values,), iqm_stat, exp.resamples, seed)
        out[metric] = g
    return out


def compare(exp: Experiment, a: list[dict], b: list[dict], seed: int) -> dict[str, Any]:
    """Every comparison of arm ``a`` against arm ``b`` over seeds, each with its 95% bootstrap
    CI (seeds resampled within each arm, seed ``seed``), and every claim's verdict."""
    out: dict[str, Any] = {}
    for name, (metric, statistic, _) in exp.comparisons.items():
        x, y = (np.array([r[metric] for r in g], dtype=float) for g in (a, b))
        function, has_ci = STATISTICS[statistic]
        out[name] = float(function(x, y))
        if has_ci:
            out[name + "_ci95"] = bootstrap_interval((x, y), function, exp.resamples, seed)
    out["verdicts"] = {c.name: VERDICTS[c.rule](out, c) for c in exp.claims}
    return out


def curve(runs: list[dict[str, Any]]) -> dict[str, list[float]]:
    """Mean and sample std over seeds of the logged return on the shortest run's steps."""
    n = min(len(r["returns"]) for r in runs)
    returns = np.stack([r["returns"][:n] for r in runs])
    return {
        "steps": runs[0]["steps"][:n].tolist(),
        "mean": np.nanmean(returns, 0).tolist(),
        "std": np.nan_to_num(sample_std(returns, 0)).tolist(),
        "seeds": [r["seed"] for r in runs],
    }


def complete(exp: Experiment, runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The runs whose every compared metric is known (an evaluated final policy)."""
    needed = {m for m, *_ in exp.comparisons.values()}
    return [r for r in runs if all(np.isfinite(r[m]) for m in needed)]


def task_summary(exp: Experiment, runs: Runs, task: str, k: int, psi: dict | None) -> dict:
    """One task: each arm's statistics and curve, and each pair's comparison once both arms
    have every seed (bootstrap seed: the task's index ``k``)."""
    groups = {}
    for arm in exp.arms.values():
        if arm.swept and psi is None:
            continue
        chosen = psi[arm.name] if arm.swept else None  # type: ignore[index]
        found = runs.group(arm.name, task, chosen, range(arm.seeds_on(task)))
        if found:
            groups[arm.name] = found
    out: dict[str, Any] = {
        "arms": {n: group_stats(exp, g, k) for n, g in groups.items()},
        "curves": {n: curve(g) for n, g in groups.items()},
        "pairs": {},
    }
    for a, b in exp.pairs:
        done = {n: complete(exp, groups.get(n, [])) for n in (a, b)}
        counts = {n: len(done[n]) for n in (a, b)}
        if any(counts[n] != exp.arms[n].seeds_on(task) for n in (a, b)):
            out["pairs"][f"{a} vs {b}"] = {"unfinished": counts}
        else:
            out["pairs"][f"{a} vs {b}"] = compare(exp, done[a], done[b], seed=k)
    return out


def sweep_summary(exp: Experiment, runs: Runs) -> dict[str, Any]:
    """The psi sweep's groups: arm -> psi -> statistics (the baseline at its own psi)."""
    rule = exp.psi_rule
    if rule is None:
        return {}
    seeds, out = rule.sweep_seeds, {}
    base = runs.group(rule.baseline, rule.task, None, seeds)
    if base:
        out[rule.baseline] = {str(base[0]["psi"]): group_stats(exp, base, SWEEP_SEED)}
    for arm in (a for a in exp.arms.values() if a.swept):
        for psi in rule.grid:
            found = runs.group(arm.name, rule.task, psi, seeds)
            if found:
                out.setdefault(arm.name, {})[str(psi)] = group_stats(exp, found, SWEEP_SEED)
    return out


def planned_folders(exp: Experiment, runs: Runs, psi: dict | None) -> list[Path]:
    return [run_folder(runs.dir, runs.base, dict(r.entry), r.seed) for r in planned(exp, psi)]


def unplanned(exp: Experiment, runs: Runs, psi: dict | None) -> list[str]:
    """The folders of ``OUT/runs`` that are no run of the plan (another plan's, or renamed)."""
    known = {p.name for p in planned_folders(exp, runs, psi)}
    found = sorted(p.name for p in runs.dir.iterdir() if p.is_dir()) if runs.dir.is_dir() else []
    return [name for name in found if name not in known]


def run_count(exp: Experiment, out: Path, runs: Runs, psi: dict | None) -> tuple[int, int]:
    """(finished, planned) over every planned run, the tuning's included."""
    folders = planned_folders(exp, runs, psi)
    done = sum(runs.read(folder) is not None for folder in folders)
    total = len(folders)
    if exp.tuning:
        found = tuning_runs(exp, out).values()
        done += sum(len(v) for v in found)
        total += math.prod(len(v) for v in exp.tuning.grid.values()) * exp.tuning.seeds
    return done, total


def summarise(exp: Experiment, out: Path) -> dict[str, Any]:
    """Everything the report shows, from the finished runs and the filed checks."""
    tuning = or_none(lambda: choose_tuning(exp, out)) if exp.tuning else None
    runs = Runs(exp, out, tuned_settings(tuning, exp))
    rule = or_none(lambda: choose_psi(exp, runs)) if exp.psi_rule else None
    psi = psi_used(rule) if rule else (None if exp.psi_rule else {})
    summary: dict[str, Any] = {"experiment": exp.name, "plan": exp.data}
    summary |= {"tuning": tuning, "psi_rule": rule}
    summary["psi_sweep"] = sweep_summary(exp, runs)
    summary["tasks"] = {t: task_summary(exp, runs, t, k, psi) for k, t in enumerate(exp.tasks)}
    if exp.pairs:
        summary["aggregates"] = aggregates.summarise_aggregates(exp, summary)
    summary["runs_finished"], summary["runs_planned"] = run_count(exp, out, runs, psi)
    summary["unplanned"] = unplanned(exp, runs, psi)
    summary["checks"] = [check_rows(exp, out, check, runs, psi) for check in exp.checks]
    for section in exp.sections:
        summary[section] = SECTIONS[section][0](out)
    return summary


# -- the oracle's checks -----------------------------------------------------------------------


def checked(exp: Experiment, check: Check, runs: Runs, psi: dict | None) -> list[dict[str, Any]]:
    """Seed 0 of each checked arm on every task (finished runs only): name, task, target, psi."""
    found = []
    for task in exp.tasks:
        for arm in check.arms:
            if exp.arms[arm].swept and psi is None:
                continue
            group = runs.group(arm, task, psi.get(arm) if psi else None, range(1))
            target = {**exp.base, **exp.arms[arm].settings}.get("variance_target", "deviation")
            found += [
                {"name": g["name"], "env": task, "target": target, "psi": g["psi"]} for g in group
            ]
    return found


def check_rows(exp: Experiment, out: Path, check: Check, runs: Runs, psi: dict | None) -> dict:
    from types import SimpleNamespace

    chosen = [SimpleNamespace(**r) for r in checked(exp, check, runs, psi)]
    first = chosen[0].target if chosen else ""
    rows = arm_check.arm_check_rows(out, chosen, exp.tasks, first, check.folder)
    return {"folder": check.folder, "rows": rows}


def evaluate_exactly(
    exp: Experiment, out: Path, tuned: dict[str, float] | None, psi: dict[str, float], echo: Echo
) -> None:
    """``safeoc evaluate RUN --exact`` of every finished run of the plan that has no exact
    evaluation yet (an experiment with ``exact = true``; its stage files ask the sweep runner
    to evaluate each run as it finishes, so this finds the runs finished before that); a run
    whose checkpoint is gone is trained again into ``OUT/retrained/`` first."""
    from safeoc.experiments.evaluation import evaluate_deep_exact

    base = stage_base(exp, tuned)
    runs = planned(exp, None) + (planned(exp, psi) if exp.psi_rule else [])
    for run in runs:
        folder = run_folder(out / "runs", base, dict(run.entry), run.seed)
        if RunFolder(folder).is_finished() and not (folder / "eval_exact" / "exact.json").is_file():
            source, how = arm_check.checkpoint_source(folder, out / arm_check.RETRAINED_DIR)
            evaluate_deep_exact(source, out=folder / "eval_exact")
            echo(f"evaluated exactly ({how}): {folder.name}")


def run_checks(exp: Experiment, out: Path, workers: int, echo: Echo, psi: dict) -> None:
    tuning = or_none(lambda: choose_tuning(exp, out)) if exp.tuning else None
    summary_runs = Runs(exp, out, tuned_settings(tuning, exp))
    for check in exp.checks:
        folders = [out / "runs" / r["name"] for r in checked(exp, check, summary_runs, psi)]
        arm_check.check_arms(
            folders,
            out,
            out / arm_check.RETRAINED_DIR,
            check.states,
            check.rollouts,
            workers,
            echo,
            check.folder,
        )


# -- the report --------------------------------------------------------------------------------


def interval(ci: list[float] | tuple[float, float], digits: int = 2) -> str:
    return f"[{number(ci[0], digits)}, {number(ci[1], digits)}]"


def seeds_text(n: int, first: int = 0) -> str:
    """``n`` seeds from ``first`` in words: "seed 0" or "seeds 0-4"."""
    return f"seed {first}" if n == 1 else f"seeds {first}-{first + n - 1}"


def relative_size(ratio: float, of: str | None = None) -> str:
    """A ratio a / b in words: "31% smaller", "14% larger", "about the same" (within 0.5%),
    "2.1 times as large" (from 2); with ``of`` (b's name) "31% smaller than PPOC's"."""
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


def cell(g: dict[str, Any], column_name: str) -> str:
    metric, _, stat = column_name.partition(":")
    m = g[metric]
    digits = 3 if metric.startswith("psi_adv") else 2 if metric == "penalties" else 1
    if stat == "mean_ci":
        return f"{number(m['mean'], digits)} {interval(m['mean_ci95'], digits)}"
    if stat == "iqm_ci":
        return f"{number(m['iqm'], digits)} {interval(m['iqm_ci95'], digits)}"
    if stat == "per_seed":
        return ", ".join(number(v, digits) for v in m["per_seed"])
    return number(m[stat], digits)


def metric_label(metric: str) -> str:
    """A run metric in words: "per-episode std"."""
    return RUN_METRICS[metric][0]


def column_label(spec: str) -> str:
    """A column "metric:stat" in words: "final return: std over seeds"."""
    metric, _, stat = spec.partition(":")
    return metric_label(metric) + COLUMN_STATS[stat]


def table_lines(exp: Experiment, rows: list[tuple[str, dict[str, Any]]]) -> list[str]:
    """A table of groups: name, psi, seeds and ``exp.columns``."""
    heads = [column_label(c) for c in exp.columns]
    lines = ["| arm | psi | seeds | " + " | ".join(heads) + " |", "|---" * (3 + len(heads)) + "|"]
    for name, g in rows:
        cells = " | ".join(cell(g, c) for c in exp.columns)
        lines.append(f"| {name} | {g['psi']} | {len(g['seeds'])} | {cells} |")
    return [*lines, ""]


def comparison_text(exp: Experiment, c: dict[str, Any]) -> str:
    parts = []
    for name, (_, statistic, label) in exp.comparisons.items():
        digits = 3 if statistic.endswith("ratio") or statistic.endswith("_p") else 2
        ci = f" {interval(c[name + '_ci95'], digits)}" if name + "_ci95" in c else ""
        parts.append(f"{label} {number(c[name], digits)}{ci}")
    return "; ".join(parts)


def pair_lines(exp: Experiment, task: str, pair: str, c: dict[str, Any]) -> list[str]:
    if "unfinished" in c:
        counts = ", ".join(
            f"{k} {v} of its {exp.arms[k].seeds_on(task)} seeds" for k, v in c["unfinished"].items()
        )
        return [f"**{pair}**: unfinished ({counts}).", ""]
    verdicts = [f"| {claim} | {v} |" for claim, v in c["verdicts"].items()]
    return [
        f"**{pair}**: {comparison_text(exp, c)}.",
        "",
        "| claim | verdict |",
        "|---|---|",
        *verdicts,
        "",
    ]


def claim_rules_lines(exp: Experiment) -> list[str]:
    if not exp.claims:
        return []
    lines = [
        "## The claims",
        "",
        f"For each pair ({'; '.join(f'{a} against {b}' for a, b in exp.pairs)}) on each task, "
        f"over every seed of both arms, with 95% bootstrap CIs ({exp.resamples:,} resamples, seeds "
        "resampled within each arm):",
        "",
    ]
    for c in exp.claims:
        label = exp.comparisons[c.comparison][2]
        test = f" and {exp.comparisons[c.test][2]} < 0.05" if c.test else ""
        rule = VERDICT_RULES[c.rule].format(bar=c.return_bar, bound=c.bound, test=test)
        lines.append(f"- **{c.name}**: {label} {c.side} {c.bound:g}; {rule}.")
    return [*lines, ""]


def tuning_lines(exp: Experiment, tuning: dict[str, Any] | None) -> list[str]:
    t = exp.tuning
    if t is None:
        return []
    lines = [
        f"## The tuning ({t.arm}, {t.task}, {seeds_text(t.seeds)}, {t.steps:,} steps)",
        "",
        f"The combination of {', '.join(t.grid)} with the highest mean final return (a tie: the "
        f"nearer to {t.reference}, in decades, then the smaller values).",
        "",
    ]
    if tuning is None:
        return [*lines, "Unfinished: nothing is chosen yet.", ""]
    lines += [f"| {', '.join(t.grid)} | mean final return |", "|---|---|"]
    lines += [f"| {k} | {number(v)} |" for k, v in tuning["mean_final_return"].items()]
    chosen = ", ".join(f"{k} **{tuning[k]}**" for k in t.grid)
    return [*lines, "", f"Chosen: {chosen}.", ""]


def psi_rule_lines(exp: Experiment, summary: dict[str, Any]) -> list[str]:
    rule, result = exp.psi_rule, summary["psi_rule"]
    if rule is None:
        return []
    lines = [
        f"## psi* ({rule.task}, {seeds_text(rule.seeds, rule.first_seed)})",
        "",
        f"For each swept arm, the largest psi of {list(rule.grid)} whose mean final return (the "
        f"mean of the last {FINAL_UPDATES} logged returns of a run) over "
        f"{seeds_text(rule.seeds, rule.first_seed)} "
        f"is at least {rule.tolerance:.0%} of {rule.baseline}'s on the same seeds (for a "
        f"negative mean: at most {1 - rule.tolerance:.0%} of its size below it); with none, "
        "the smallest psi of the grid.",
        "",
    ]
    if "risk_return" in exp.figures and summary["psi_sweep"]:
        lines += ["![risk and return of the psi sweep](risk_return.png)", ""]
    rows = [(arm, g) for arm, by_psi in summary["psi_sweep"].items() for g in by_psi.values()]
    lines += table_lines(exp, rows) if rows else []
    if result is None:
        return [*lines, "The sweep is unfinished: psi* is not chosen yet.", ""]
    lines.append(
        f"The bar: {number(result['bar'])} ({rule.baseline} "
        f"{number(result['baseline_mean_final_return'])})."
    )
    for arm, r in result["arms"].items():
        note = (
            " (no psi reaches the bar: the smallest of the grid)" if r["no_psi_within_bar"] else ""
        )
        trained = r.get("trained_with")
        if trained is not None and trained != r["psi_star"]:
            note += (
                f"; **its main runs were trained with psi = {trained}**: {rule.trained_with_why}"
            )
        lines.append(f"- {arm}: **psi* = {r['psi_star']}**{note}")
    return [*lines, ""]


def verdict_count(summary: dict[str, Any], pair: str) -> str:
    found = [
        v
        for task in summary["tasks"].values()
        for v in task["pairs"].get(pair, {}).get("verdicts", {}).values()
    ]
    if not found:
        return "no claim decided yet"
    counts = [f"{found.count(v)} {v}" for v in dict.fromkeys(found)]
    return f"{len(found)} claims: " + ", ".join(counts)


def compared_size(c: dict[str, Any], name: str, statistic: str) -> str:
    """A comparison in words: a ratio as a relative size ("26% smaller"), a difference as its
    value with its 95% interval ("+85 [-53.7, 219]")."""
    if statistic.endswith("ratio"):
        return relative_size(c[name])
    low, high = c[name + "_ci95"]
    return f"{c[name]:+.3g} [{low:.3g}, {high:.3g}]"


def closing_lines(exp: Experiment, summary: dict[str, Any]) -> list[str]:
    """Per task and pair the compared ratios in words and the differences with their
    intervals, with the claims' verdicts, then the verdicts counted over the tasks."""
    parts = []
    for task, t in summary["tasks"].items():
        for pair, c in t["pairs"].items():
            if "verdicts" not in c:
                continue
            a, b = pair.split(" vs ")
            sizes = [
                f"{label} {compared_size(c, name, statistic)}"
                for name, (_, statistic, label) in exp.comparisons.items()
                if statistic.endswith(("ratio", "difference"))
            ]
            verdicts = ", ".join(f"{k}: {v}" for k, v in c["verdicts"].items())
            psi = t["arms"][a]["psi"]
            parts.append(
                f"On {task}, {a} (psi {psi}) against {b}: {', '.join(sizes)} ({verdicts})."
            )
    if not parts:
        return [
            "## What the variance penalty buys",
            "",
            "Not decided yet: the claims need every seed of both arms of a pair.",
            "",
        ]
    counts = "; ".join(f"{a} vs {b}: {verdict_count(summary, f'{a} vs {b}')}" for a, b in exp.pairs)
    return [
        "## What the variance penalty buys",
        "",
        " ".join(parts),
        "",
        f"Over the tasks: {counts}.",
        "",
    ]


def figure_name(exp: Experiment, task: str) -> str:
    prefix = exp.figures.get("curves", {}).get("prefix", "curves")
    return f"{prefix}_{task.split('/')[-1].lower().replace('-', '_')}.png"


def task_lines(exp: Experiment, task: str, t: dict[str, Any]) -> list[str]:
    lines = [f"## {task}", ""]
    if not t["arms"]:
        return [*lines, "No run of this task has finished yet.", ""]
    if "curves" in exp.figures:
        lines += [f"![{task}]({figure_name(exp, task)})", ""]
    lines += table_lines(exp, list(t["arms"].items()))
    for pair, c in t["pairs"].items():
        lines += pair_lines(exp, task, pair, c)
    if task in exp.notes:
        lines += [exp.notes[task].strip(), ""]
    return lines


def check_lines(exp: Experiment, summary: dict[str, Any]) -> list[str]:
    lines = []
    for check, filed in zip(exp.checks, summary["checks"], strict=True):
        heading = check.heading or arm_check.HEADING
        lines += arm_check.arm_check_lines(filed["rows"], check.folder, heading, check.note.strip())
    return lines


def unplanned_lines(names: list[str]) -> list[str]:
    if not names:
        return []
    n = len(names)
    what = "folder of runs/ is not a run" if n == 1 else "folders of runs/ are not runs"
    return [f"{n} {what} of this plan: {', '.join(names)} (not counted anywhere).", ""]


def render_report(exp: Experiment, summary: dict[str, Any], provenance: str) -> str:
    arms = "; ".join(
        f"{a.name} ({', '.join(f'{k} {v}' for k, v in a.settings.items())}) on "
        f"{a.seeds_text()} seeds"
        for a in exp.arms.values()
    )
    lines = [
        f"# {exp.title}",
        "",
        "```",
        f"safeoc reproduce {exp.name}   # every stage, the checks, this report",
        f"safeoc reproduce {exp.name} --report-only   # this report from the committed runs",
        "```",
        "",
        *([exp.about, ""] if exp.about else []),
        f"Tasks {', '.join(exp.tasks)}; {exp.base.get('total_steps', 'default'):,} environment "
        f"steps per run; arms: {arms}; each final policy evaluated over {exp.eval_episodes} "
        "stochastic episodes. Every std is the sample std (ddof 1). The plan is "
        f"`{exp.path.name}`.",
        "",
        provenance,
        "",
        f"**Runs finished: {summary['runs_finished']} of {summary['runs_planned']}**.",
        "",
        *unplanned_lines(summary["unplanned"]),
        *tuning_lines(exp, summary["tuning"]),
        *psi_rule_lines(exp, summary),
        *claim_rules_lines(exp),
    ]
    if "arms_risk_return" in exp.figures:
        lines += [
            "## Risk and return on each task",
            "",
            f"![each seed's final policy]({ARMS_FIGURE})",
            "",
            "Each small point is one seed's final policy, each large one an arm's means "
            "over its seeds.",
            "",
        ]
    for task, t in summary["tasks"].items():
        lines += task_lines(exp, task, t)
    for section in exp.sections:
        lines += SECTIONS[section][1](summary.get(section))
    lines += deep_figure_lines(exp, summary)
    lines += check_lines(exp, summary)
    lines += aggregates.aggregate_lines(
        exp, summary.get("aggregates", {}), metric_label, aggregates.has_profiles(exp, summary)
    )
    lines += closing_lines(exp, summary)
    return "\n".join(lines)


# -- figures and extra sections ----------------------------------------------------------------

ARMS_FIGURE = "risk_return_tasks.png"


def save_figures(exp: Experiment, out: Path, summary: dict[str, Any]) -> None:
    from safeoc.plotting import experiments as plots

    if "curves" in exp.figures:
        bars = exp.figures["curves"].get("bars")
        for task, t in summary["tasks"].items():
            if t["curves"]:
                path = out / figure_name(exp, task)
                plots.save_curves(path, task, t["curves"], t["arms"], bars, column_label)
    if "risk_return" in exp.figures and summary["psi_sweep"]:
        spec = exp.figures["risk_return"]
        plots.save_risk_return(
            out / "risk_return.png",
            summary["psi_sweep"],
            exp.psi_rule.task,
            spec["x"],
            spec["y"],
            exp.psi_rule.baseline,
            column_label,
        )
    if "fourrooms" in exp.figures:
        fourrooms_figures(exp, out, summary)
    if "point_fourrooms" in exp.figures:
        point_fourrooms_figures(exp, out, summary)
    if exp.pairs and aggregates.has_profiles(exp, summary):
        aggregates.save_profiles(exp, summary, out / aggregates.PROFILE_FIGURE, metric_label)
    if "arms_risk_return" in exp.figures and any(t["arms"] for t in summary["tasks"].values()):
        plots.save_arms_risk_return(
            out / ARMS_FIGURE, {k: t["arms"] for k, t in summary["tasks"].items()}
        )


CALIBRATION_FILE = "critic_calibration.json"


def read_calibration(out: Path) -> dict[str, Any] | None:
    path = out / CALIBRATION_FILE
    return read_json(path) if path.is_file() else None


def calibration_lines(calibration: dict[str, Any] | None) -> list[str]:
    """The paper's variance target against the Monte Carlo oracle on the critic study's runs
    of these tasks (``critic_calibration.json``, written by ``safeoc reproduce critic-study
    --fig5-out``)."""
    if not calibration:
        return []
    lines = [
        "## The variance critic against Monte Carlo: the bias of the paper's target",
        "",
        "Measured by `safeoc check-critic` on the critic study's runs of these tasks (one seed, "
        f"every target trained side by side; [{calibration['source']}]({calibration['source']})):"
        " median sigma / Monte Carlo variance [interquartile range] and the share of states "
        "within a factor 2, against the constant predictor and the `deviation` target; a ratio "
        "above 1 is an overestimate, which psi penalises as if it were risk. `MC noise`: the "
        "oracle's own, the median relative standard error of the MC variance over the states"
        + share_noise([c["states"] for c in calibration["checks"] if "states" in c])
        + ".",
        "",
        "| task | psi | step | paper's target (td) | deviation | constant | (Q - MC mean)^2 / "
        "MC variance | MC noise |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in calibration["checks"]:
        cells = []
        for name in ("td", "deviation", "constant"):
            e = c["variance"][name]
            within = 100 * e["within_factor_2"]
            cells.append(f"{e['median_ratio']:.2f} {interval(e['ratio_iqr'])}, {within:.0f}%")
        noise = "-" if c.get("noise") is None else f"{c['noise']:.2f}"
        lines.append(
            f"| {c['env']} | {c['psi']} | {c['step']:,} | {' | '.join(cells)} | {c['floor']:.2f} "
            f"| {noise} |"
        )
    return [*lines, *(["", calibration["note"]] if calibration.get("note") else []), ""]


def share_noise(states: list[int]) -> str:
    """What the K states of a check make of its share within a factor 2: the binomial standard
    error sqrt(0.7 * 0.3 / K) at the 70% bar, for the fewest states of the checks."""
    if not states:
        return ""
    k = min(states)
    se = 100 * math.sqrt(0.7 * 0.3 / k)
    return (
        f"; the share within a factor 2 over {k} states has a binomial standard error of "
        f"{se:.0f} points at 70%, so a share within about {1.25 * se:.0f} points of the 70% "
        "bar is within the check's noise"
    )


TABULAR_FOURROOMS = Path("fourrooms") / "summary.json"  # beside OUT: results/fourrooms


def read_tabular_fourrooms(out: Path) -> dict[str, Any] | None:
    """The claims of ``safeoc reproduce fourrooms`` (``results/fourrooms/summary.json`` when
    ``out`` is ``results/NAME``), or None where that report is not beside ``out``."""
    path = out.parent / TABULAR_FOURROOMS
    return read_json(path)["claims"] if path.is_file() else None


def tabular_fourrooms_lines(claims: dict[str, Any] | None) -> list[str]:
    """The tabular four rooms' claims beside the deep ones: each ratio Safe OC / option-critic
    with its 95% CI and whether it was reproduced."""
    lines = ["## The tabular method on the same task", ""]
    if not claims:
        missing = "The tabular report (`results/fourrooms/summary.json`) is not beside this one."
        return [*lines, missing, ""]
    lines += [
        "`safeoc reproduce fourrooms` ([report](../fourrooms/report.md)): tabular Safe OC "
        "against option-critic, 50 trials each, on the same task.",
        "",
        "| claim | Safe OC / option-critic [95% CI] | reproduced |",
        "|---|---|---|",
    ]
    for c in claims.values():
        ratio = f"{number(c['ratio_safe_over_oc'], 3)} {interval(c['ratio_ci95'], 3)}"
        lines.append(f"| {c['claim']} | {ratio} | {c['reproduced']} |")
    return [*lines, ""]


SECTIONS: dict[str, tuple[Callable[[Path], Any], Callable[[Any], list[str]]]] = {
    "critic_calibration": (read_calibration, calibration_lines),
    "tabular_fourrooms": (read_tabular_fourrooms, tabular_fourrooms_lines),
}
FIGURES = ("curves", "risk_return", "arms_risk_return", "fourrooms", "point_fourrooms")
FOURROOMS_START = (2, 2)  # the trajectories' start cell, as in ``safeoc reproduce fourrooms``


def main_groups(exp: Experiment, out: Path, summary: dict[str, Any], task: str) -> dict:
    """The finished main runs of every arm on ``task`` (its psi* where swept), by arm."""
    tuned = summary["tuning"]
    runs = Runs(exp, out, tuned_settings(tuned, exp) if tuned else None)
    psi = psi_used(summary["psi_rule"]) if summary["psi_rule"] else {}
    groups = {}
    for arm in exp.arms.values():
        if arm.swept and arm.name not in psi:
            continue
        found = runs.group(arm.name, task, psi.get(arm.name), range(arm.seeds_on(task)))
        if found:
            groups[arm.name] = found
    return groups


def seed_zero_runs(exp: Experiment, out: Path, summary: dict[str, Any]) -> dict[str, Path]:
    """Seed 0's finished main run of each arm on the experiment's first task, by arm."""
    groups = main_groups(exp, out, summary, exp.tasks[0])
    return {arm: out / "runs" / g[0]["name"] for arm, g in groups.items() if g[0]["seed"] == 0}


def file_point_maps(exp: Experiment, out: Path, echo: Echo) -> None:
    """The continuous four rooms' Monte Carlo maps and paths of seed 0 of each arm
    (``evaluation.point_fourrooms_maps``, ``episodes`` per cell: the figure's setting, 30 by
    default), filed in each run's ``eval/`` once; a run whose checkpoint is gone is trained again
    into ``OUT/retrained/`` first, as the oracle's checks do."""
    from safeoc.experiments.evaluation import POINT_FILE, point_fourrooms_maps

    episodes = int(exp.figures["point_fourrooms"].get("episodes", 30))
    for arm, run in seed_zero_runs(exp, out, summarise(exp, out)).items():
        if not (run / "eval" / POINT_FILE).is_file():
            source, how = arm_check.checkpoint_source(run, out / arm_check.RETRAINED_DIR)
            point_fourrooms_maps(source, episodes=episodes, into=run)
            echo(f"Monte Carlo maps and paths of {arm}, seed 0 ({how}): {run.name}")


def point_fourrooms_figures(exp: Experiment, out: Path, summary: dict[str, Any]) -> None:
    """``deep_fig2_return.png`` and ``deep_fig2_td_error.png`` once every arm has every seed
    (``save_deep_fig2``), ``deep_fig3_paths.png`` (three episodes of seed 0 of each arm from
    cell (2, 2), options coloured) and ``deep_fig4_variance.png`` (the Monte Carlo variance of
    the discounted return from each cell's centre, seed 0 of each arm, on one scale), from the
    filed maps."""
    import gymnasium as gym

    from safeoc.checkpoint import load_arrays
    from safeoc.experiments.evaluation import POINT_FILE
    from safeoc.plotting.grid import save_point_paths, save_value_maps

    groups = main_groups(exp, out, summary, exp.tasks[0])
    if groups and all(len(g) == exp.arms[a].seeds_on(exp.tasks[0]) for a, g in groups.items()):
        save_deep_fig2(out, groups)
    files = {a: r / "eval" / POINT_FILE for a, r in seed_zero_runs(exp, out, summary).items()}
    files = {a: f for a, f in files.items() if f.is_file()}
    if not files:
        return
    base = gym.make(exp.tasks[0], **exp.base.get("env_kwargs", {})).unwrapped
    kind, keys = "safeoc-point-fourrooms-v1", ("variance", "positions", "options", "episodes")
    arrays = {a: load_arrays(f, kind, keys) for a, f in files.items()}
    cells = base.grid.cells
    panels = {
        f"{arm} (seed 0)": [
            (p[~np.isnan(p[:, 0])], o[o >= 0])
            for p, o in zip(a["positions"], a["options"], strict=True)
        ]
        for arm, a in arrays.items()
    }
    n_options = int(exp.base.get("n_options", 2))
    save_point_paths(out / "deep_fig3_paths.png", base.grid, base.goal_state, panels, n_options)
    maps = {
        f"{arm}, seed 0\n({int(a['episodes'])} episodes per cell)": np.array(
            [a["variance"][c] if c != base.goal_cell else 0.0 for c in cells]
        )
        for arm, a in arrays.items()
    }
    label = "variance of the discounted return\n(Monte Carlo from each cell's centre)"
    save_value_maps(out / "deep_fig4_variance.png", base.grid, maps, label, base.goal_state)


def deep_figure_lines(exp: Experiment, summary: dict[str, Any]) -> list[str]:
    """The report's section of the deep Figs. 2-4 of a four-rooms experiment, once every
    planned run has finished (the figures are drawn from all of them)."""
    kind = next((k for k in ("fourrooms", "point_fourrooms") if k in exp.figures), None)
    if kind is None or summary["runs_finished"] != summary["runs_planned"]:
        return []
    if kind == "fourrooms":
        fig3 = (
            "deep_fig3_trajectories.png",
            "three episodes of seed 0's tabulated policy of "
            f"each arm from cell {FOURROOMS_START}, sampled on the exact model",
        )
        fig4 = "the exact variance of return from each start cell, the mean over seeds"
    else:
        fig3 = (
            "deep_fig3_paths.png",
            f"three episodes of seed 0 of each arm from cell {FOURROOMS_START}",
        )
        fig4 = "the Monte Carlo variance of the discounted return from each cell's centre, seed 0"
    return [
        "## The deep Figs. 2-4",
        "",
        "![the logged return](deep_fig2_return.png) ![the mean |TD error|](deep_fig2_td_error.png)",
        "",
        "Fig. 2: each arm's logged return and mean |TD error| per update, mean +- std over its "
        "seeds.",
        "",
        f"![Fig. 3]({fig3[0]})",
        "",
        f"Fig. 3: {fig3[1]}, the options coloured.",
        "",
        "![Fig. 4](deep_fig4_variance.png)",
        "",
        f"Fig. 4: {fig4}, every arm on one colour scale.",
        "",
    ]


def save_deep_fig2(out: Path, groups: dict[str, list[dict[str, Any]]]) -> None:
    """``deep_fig2_return.png`` and ``deep_fig2_td_error.png``: each arm's logged return and
    mean |TD error| per update, mean +- std over its seeds (``groups``: arm -> runs)."""
    from safeoc.plotting.curves import save_learning_curves

    for key, label, name in (
        ("returns", "logged return (mean of the last 100 episodes)", "deep_fig2_return.png"),
        ("abs_td_mean", "mean |TD error| per update", "deep_fig2_td_error.png"),
    ):
        curves = {}
        for arm, g in groups.items():
            values = [
                r["returns"]
                if key == "returns"
                else column(RunFolder(out / "runs" / r["name"]).read_progress(), key)
                for r in g
            ]
            n = min(len(v) for v in values)
            curves[arm] = np.stack([v[:n] for v in values])
        save_learning_curves(
            out / name, curves, label, window=1, xlabel="update", runs_label="seeds"
        )


def fourrooms_figures(exp: Experiment, out: Path, summary: dict[str, Any]) -> None:
    """The deep Figs. 2-4 on a four-rooms task, from the run folders' logs and exact
    evaluations: ``deep_fig2_return.png`` and ``deep_fig2_td_error.png`` (the logged return and
    mean |TD error| per update, mean +- std over seeds), ``deep_fig3_trajectories.png`` (three
    episodes of seed 0's tabulated policy of each arm from cell ``FOURROOMS_START``, sampled on
    the exact model, options coloured) and ``deep_fig4_variance.png`` (the exact variance of
    return per start cell, the mean over seeds, every arm on one scale)."""
    import gymnasium as gym

    from safeoc.envs.model import tabular_model
    from safeoc.plotting.grid import save_trajectories, save_value_maps
    from safeoc.tabular.exact import OptionPolicy
    from safeoc.tabular.montecarlo import sample_trajectory

    task = exp.tasks[0]
    groups = main_groups(exp, out, summary, task)
    exact = {
        arm: [out / "runs" / r["name"] / "eval_exact" / "exact.npz" for r in g]
        for arm, g in groups.items()
    }
    if not exact or not all(p.is_file() for paths in exact.values() for p in paths):
        return  # every run's exact evaluation, or no figure
    env = gym.make(task, **exp.base.get("env_kwargs", {})).unwrapped
    model = tabular_model(env)
    save_deep_fig2(out, groups)
    rng, panels = np.random.default_rng(11), {}
    start = env.grid.state_of(FOURROOMS_START)
    for arm, paths in exact.items():
        with np.load(paths[0], allow_pickle=False) as a:
            policy = OptionPolicy(pi=a["pi"], beta=a["beta"], mu=a["mu"])
        n_options = policy.beta.shape[-1]
        panels[f"{arm} (seed {groups[arm][0]['seed']})"] = [
            sample_trajectory(policy, model, start, rng, 500) for _ in range(3)
        ]
    save_trajectories(
        out / "deep_fig3_trajectories.png", env.grid, env.goal_state, panels, n_options
    )
    maps = {}
    for arm, paths in exact.items():
        variances = []
        for path in paths:
            with np.load(path, allow_pickle=False) as a:
                variances.append(a["start_var"])
        maps[f"{arm}, exact ({len(paths)} seeds)"] = np.mean(variances, axis=0)
    label = "variance of the discounted return (exact, mean over seeds)"
    save_value_maps(out / "deep_fig4_variance.png", env.grid, maps, label, env.goal_state)


# -- provenance --------------------------------------------------------------------------------

PROVENANCE_FILE = "provenance.json"
PACKAGE = Path(__file__).resolve().parents[1]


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
    ``package`` have uncommitted changes; None outside a git checkout."""
    commit = git_output("rev-parse", "HEAD", where=package)
    if not commit:
        return None
    dirty = git_output("status", "--porcelain", "--untracked-files=no", "--", ".", where=package)
    return commit + (" (with uncommitted changes)" if dirty else "")


def record_provenance(out: Path) -> None:
    """Write ``provenance.json`` (the training code's commit) unless the folder has one; a later
    commit launching the experiment again is added under ``resumed_by``."""
    import safeoc

    path = out / PROVENANCE_FILE
    now = {"commit": code_commit(), "safeoc_version": safeoc.__version__}
    if not path.is_file():
        runs = out / "runs"
        earlier = runs.is_dir() and any(runs.glob("*/result.json"))
        # Runs finished before the record began were trained by a commit nobody wrote down.
        write_json(path, {"commit": None, "resumed_by": [now]} if earlier else now)
        return
    saved = read_json(path)
    if saved.get("commit") != now["commit"] and now not in saved.get("resumed_by", []):
        write_json(path, saved | {"resumed_by": [*saved.get("resumed_by", []), now]})


def provenance_line(out: Path) -> str:
    path = out / PROVENANCE_FILE
    if not path.is_file():
        return "The commit that trained these runs is not recorded (no provenance.json)."
    saved = read_json(path)
    if saved.get("commit"):
        line = f"Trained by safeoc commit `{saved['commit']}`"
    else:
        line = "The commit that trained the first runs is not recorded"
    later = [r.get("commit") or "unknown" for r in saved.get("resumed_by", [])]
    if not later:
        return line + "."
    return (
        f"{line}; launched again (resuming runs or adding new ones) by "
        + ", ".join(f"`{c}`" for c in later)
        + "."
    )


# -- the whole experiment ----------------------------------------------------------------------


def report(exp: Experiment, out: Path) -> dict[str, Any]:
    """summary.json, report.md and the figures from the finished runs and filed checks."""
    summary = summarise(exp, out)
    save_figures(exp, out, summary)
    write_json(out / "summary.json", summary)
    write_text(out / "report.md", render_report(exp, summary, provenance_line(out)))
    return summary


def reproduce(
    exp: Experiment,
    out: Path,
    backend: str = "local",
    workers: int = 1,
    address: str | None = None,
    report_only: bool = False,
    echo: Echo = print,
) -> dict[str, Any]:
    """Every stage, the checks and the report (the module docstring's steps)."""
    from safeoc.experiments.sweeps import run_stage

    if exp.study:
        return run_study(exp, out, workers, echo, report_only)
    if report_only:
        if not (out / "runs").is_dir():
            raise ExperimentError(f"{out / 'runs'} holds no runs to report on")
        check_experiment_folder(exp, out, report_only=True)
        return report(exp, out)

    def stage(k: int, text: str) -> None:
        path = out / f"{exp.stage_prefix}_stage{k}.toml"
        run_stage(path, text, stage_runs_folder(exp, out, k), backend, workers, address, echo)

    check_experiment_folder(exp, out)
    with made_folder(out):
        record_provenance(out)
    tuned = None
    if exp.tuning:
        stage(0, tuning_text(exp))
        tuned = tuned_settings(choose_tuning(exp, out), exp)
        echo(f"tuned: {tuned}")
    base = stage_base(exp, tuned)
    stage(1, stage_text(exp, 1, planned(exp, None), base))
    psi: dict[str, float] = {}
    if exp.psi_rule:
        psi = psi_used(choose_psi(exp, Runs(exp, out, tuned)))
        echo(f"psi* = {psi}")
        stage(2, stage_text(exp, 2, planned(exp, psi), base))
    if exp.data.get("exact", False):
        evaluate_exactly(exp, out, tuned, psi, echo)
    run_checks(exp, out, workers, echo, psi)
    if "point_fourrooms" in exp.figures:
        file_point_maps(exp, out, echo)
    return report(exp, out)


def stage_runs_folder(exp: Experiment, out: Path, k: int) -> Path:
    """Where stage ``k``'s runs are: ``OUT/tuning`` for the tuning (stage 0), a study's runs
    folder for its one stage, else ``OUT/runs``."""
    if exp.study:
        return Path(exp.study.runs)
    return out / ("tuning" if k == 0 else "runs")


def launch_status(exp: Experiment, out: Path) -> list[str]:
    """Where a launch of ``exp`` in ``out`` stands, nothing trained or written
    (``safeoc reproduce NAME --status``): for each stage, its file's runs as
    ``safeoc sweep FILE --status`` counts them, or why the stage has no file yet."""
    from safeoc.experiments.sweeps import status_lines, sweep_status

    if out.exists() and not out.is_dir():
        raise ExperimentError(f"{out} is a file, not a folder")
    if not out.is_dir():
        raise ExperimentError(f"{out} holds no launch of {exp.name}: nothing has started")
    launched = any(out.glob(f"{exp.stage_prefix}_stage*.toml"))
    shipped_study = bool(exp.study) and not launched and (out / "report.md").is_file()
    check_experiment_folder(exp, out, report_only=shipped_study)  # as a launch does
    if exp.study and (launched or shipped_study):
        return study_status(exp, out)
    if not launched:
        raise ExperimentError(f"{out} holds no launch of {exp.name}: nothing has started")
    stages = ([0] if exp.tuning else []) + [1] + ([2] if exp.psi_rule else [])
    lines = []
    for k in stages:
        path = out / f"{exp.stage_prefix}_stage{k}.toml"
        if not path.is_file():
            needs = {1: " (it needs the tuning)" if exp.tuning else "", 2: " (it needs psi*)"}
            lines.append(f"stage {k}: not planned yet{needs.get(k, '')}")
            continue
        name, states = sweep_status(path, stage_runs_folder(exp, out, k))
        lines += [f"stage {k} ({path.name}):"] + [f"  {x}" for x in status_lines(name, states)]
    return lines


def study_status(exp: Experiment, out: Path) -> list[str]:
    """A critic study's launch: its checks filed, and, from its stage file, each run as
    finished once every check of it is filed (as the study counts it), else as trained so
    far; a study's folder without its stage file (a committed one: its runs are elsewhere)
    gives its checks alone."""
    from safeoc.experiments.critic_study import CHECK_FILE, check_files
    from safeoc.experiments.sweeps import RunState, load_sweep, run_state, status_lines

    assert exp.study is not None
    filed = len(list(out.glob(f"runs/*/step_*/{CHECK_FILE}")))
    report = ", its report written" if (out / "report.md").is_file() else ""
    lines = [f"{filed} checks filed under {out / 'runs'}{report}"]
    path = out / f"{exp.stage_prefix}_stage1.toml"
    if not path.is_file():
        return [*lines, f"no stage file in {out}: its runs are not counted"]
    sweep = load_sweep(path, stage_runs_folder(exp, out, 1))
    at = exp.study.check_at
    states = [
        RunState(Path(spec.folder).name, "finished")
        if all(p.is_file() for p in check_files(spec, at, out))
        else run_state(spec)
        for spec in sweep.runs
    ]
    lines.append(f"stage 1 ({path.name}), a run finished once each of its checks is filed:")
    return lines + [f"  {x}" for x in status_lines(sweep.name, states)]


def check_experiment_folder(exp: Experiment, out: Path, report_only: bool = False) -> None:
    """Refuse an ``--out`` that holds anything but this experiment's own earlier launch: its
    stage files, its report (``summary.json`` naming it; a study's: its title heading
    ``report.md``) or only a provenance record (``report_only``: or runs with no report yet);
    a folder with another experiment's stage files or report is refused by name."""
    summary = read_json(out / "summary.json") if (out / "summary.json").is_file() else None
    other = summary.get("experiment") if isinstance(summary, dict) else None
    if other is not None and other != exp.name:
        raise ExperimentError(
            f"{out} holds experiment {other!r}, not {exp.name!r}; choose another --out"
        )

    def own(folder: Path) -> bool:
        stages = {p.name.split("_stage")[0] for p in folder.glob("*_stage*.toml")}
        if stages:
            return exp.stage_prefix in stages
        if isinstance(summary, dict):
            return other == exp.name or (bool(exp.study) and report_title(folder) == exp.title)
        if report_only:  # runs without a report yet: the report is made from them
            return True
        return sorted(p.name for p in folder.iterdir()) in (
            [PROVENANCE_FILE],
            [".safeoc", PROVENANCE_FILE],
        )

    try:
        check_own_output(
            out, own, f"the runs and report of experiment {exp.name!r}", inputs=(exp.path,)
        )
    except ValueError as err:
        raise ExperimentError(str(err)) from None


def report_title(folder: Path) -> str | None:
    """The title heading ``folder/report.md``, if there is one."""
    path = folder / "report.md"
    return path.read_text().partition("\n")[0].removeprefix("# ") if path.is_file() else None


def study_header(exp: Experiment) -> dict[str, Any]:
    """A critic study's report head: its title, its two commands and its design."""
    run = f"safeoc reproduce {exp.name}"
    commands = [f"{run} --workers 2", f"{run} --report-only"]
    return {"title": exp.title, "commands": commands, "design": exp.about}


def run_study(exp: Experiment, out: Path, workers: int, echo: Echo, report_only: bool) -> dict:
    """A critic study (``Study``): its one stage trained and checked at each step, resumable
    (``critic_study.train_and_check``), then its report from the filed checks alone."""
    from safeoc.experiments import critic_study

    s = exp.study
    assert s is not None
    if not report_only:
        check_experiment_folder(exp, out)
        path = out / f"{exp.stage_prefix}_stage1.toml"
        with made_folder(out):
            write_text(path, stage_text(exp, 1, planned(exp, None), exp.base))
        critic_study.train_and_check(
            path, Path(s.runs), out, s.check_at, s.states, s.rollouts, 0, workers, echo
        )
    elif not (out / "runs").is_dir():
        raise ExperimentError(f"{out / 'runs'} holds no filed checks to report on")
    else:
        check_experiment_folder(exp, out, report_only=True)
    return critic_study.study_report(out, study_header(exp))
