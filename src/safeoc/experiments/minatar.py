"""Safe-PPOC on MinAtar's games: PPO, PPOC and Safe-PPOC over seeds, with every rule stated
before any run (the plan: docs/deep.md, "MinAtar's games").

``safeoc reproduce minatar --out DIR`` is three stages of the project's sweep runner (finished
runs skipped, unfinished ones resumed, locally or on Ray):

0. tuning, into ``DIR/tuning``: PPOC (psi 0) on ``sweep_game``, learning rate x action entropy
   bonus (``learning_rates`` x ``ent_coefs``), ``tuning_seeds`` seeds of ``tuning_steps``
   steps; the pair with the highest mean final return is kept for every later run
   (``choose_tuning``; a tie goes to the pair nearer Pgx's, 3e-4 and 0.01, in decades, then to
   the smaller learning rate, then to the smaller entropy bonus);
1. stage 1, into ``DIR/runs``: Safe-PPOC (the default ``deviation`` target) for each psi of
   ``psi_grid`` and PPOC, on ``sweep_seeds`` seeds of ``sweep_game``;
2. psi*: the largest psi whose mean final return over those seeds is at least ``tolerance`` x
   PPOC's (the smallest psi of the grid when none is; ``risky_mujoco.choose_psis``);
3. stage 2: PPO (1 option), PPOC and Safe-PPOC with psi* on ``seeds`` seeds of every game;
4. the Monte Carlo oracle (``safeoc check-critic``, ``check_states`` x ``check_rollouts``) on
   the final checkpoint of seed 0 of Safe-PPOC on every game (``arm_check.check_arms``, filed in
   ``DIR/arm_checks``): a diagnostic of the variance critic the penalty acts through, not a
   claim; then the same checks (the same states) with ``recheck_rollouts`` roll-outs per state,
   filed in ``DIR/arm_rechecks``, since at 50 roll-outs the Monte Carlo variance's own noise
   can put even an exact head outside a factor 2 at many states (benchmarks/oracle_noise.py).

Every run of stages 1 and 2 is evaluated over ``eval_episodes`` episodes per mode when it
finishes (the tuning runs are not evaluated). The settings shared by every run (``BASE``: the
rollout, the update, the losses' weights, the reward scaling, the variance target and the
compiled path; and the tuned pair) are written into each stage's sweep file, so a later change
of one of those defaults changes no run. Before stage 0 trains anything, every stage's sweep
file is built and checked (stage 2 with each psi of the grid as psi*), so a bad setting stops
the command at once.
"""

from __future__ import annotations

import json
import math
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from safeoc.experiments import PRESET_COMPILER
from safeoc.experiments.arm_check import (
    HEADING,
    RETRAINED_DIR,
    arm_check_lines,
    arm_check_rows,
    check_arms,
)
from safeoc.experiments.risky_mujoco import (
    PSI_GRID,
    RiskyRun,
    RiskySettings,
    choose_psis,
    compare,
    figure_name,
    group_stats,
    interval,
    learning_curve,
    number,
    read_run,
    result_rows,
    seeds_text,
    verdict,
    write_report_files,
)
from safeoc.runs import RunFolder, deep_final_return, refuse_two_runs_of_one_setting

GAMES = ("MinAtar/Breakout-v1", "MinAtar/Asterix-v1", "MinAtar/Seaquest-v1")
# The ids MinAtar registers: v0 with the full action set, v1 with each game's minimal one.
KNOWN_GAMES = tuple(
    f"MinAtar/{game}-{version}"
    for game in ("Asterix", "Breakout", "Freeway", "Seaquest", "SpaceInvaders")
    for version in ("v0", "v1")
)
TARGET = "deviation"
BASE: dict[str, Any] = {
    "network": "cnn",
    "num_envs": 8,
    "n_steps": 128,
    "n_epochs": 3,
    "n_minibatches": 4,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip": 0.2,
    "vf_coef": 0.5,
    "sigma_coef": 0.5,
    "option_ent_coef": 0.01,
    "deliberation_cost": 0.0,
    "max_grad_norm": 0.5,
    "anneal_lr": True,
    "norm_adv": True,
    "scale_rewards": True,
    "reward_clip": 10.0,
    "variance_target": TARGET,
    "variance_lambda": 1.0,
    "compiler": PRESET_COMPILER,
}
REFERENCE = (3e-4, 0.01)  # Pgx's learning rate and entropy bonus
STAGE_FILES = ("minatar_tuning.toml", "minatar_stage1.toml", "minatar_stage2.toml")
SAFE, PPOC, PPO = "Safe-PPOC", "PPOC", "PPO"


@dataclass(frozen=True)
class MinatarSettings:
    """What the MinAtar experiment trains (the defaults are the full experiment)."""

    games: tuple[str, ...] = GAMES
    sweep_game: str = GAMES[0]
    psi_grid: tuple[float, ...] = PSI_GRID
    seeds: int = 5
    sweep_seeds: int = 3
    steps: int = 2_000_000
    tolerance: float = 0.9
    eval_episodes: int = 100
    learning_rates: tuple[float, ...] = (1e-4, 3e-4, 1e-3)
    ent_coefs: tuple[float, ...] = (0.003, 0.01)
    tuning_seeds: int = 2
    tuning_steps: int = 1_000_000
    check_states: int = 30  # the oracle on seed 0 of Safe-PPOC per game: states x roll-outs
    check_rollouts: int = 50
    recheck_rollouts: int = 200  # the same checks again with more roll-outs (0: none)

    def __post_init__(self) -> None:
        unknown = [g for g in self.games if g not in KNOWN_GAMES]
        if unknown:
            raise ValueError(
                f"{unknown[0]!r} is not a MinAtar game: MinAtar/NAME-v1 (or -v0, the full action "
                "set) with NAME one of Asterix, Breakout, Freeway, Seaquest, SpaceInvaders"
            )
        if len(set(self.games)) != len(self.games):
            raise ValueError(f"games must be distinct, got {self.games}")
        # The psi rule's own checks (games, grid, seeds, tolerance) apply as they are.
        self.psi_settings()
        for name in ("tuning_seeds", "tuning_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("check_states", "check_rollouts"):
            if getattr(self, name) < 2:
                raise ValueError(f"{name} must be >= 2, got {getattr(self, name)!r}")
        if self.recheck_rollouts == 1 or self.recheck_rollouts < 0:
            raise ValueError(f"recheck_rollouts must be 0 or >= 2, got {self.recheck_rollouts!r}")
        for name in ("learning_rates", "ent_coefs"):
            values = getattr(self, name)
            if not values or any(not (isinstance(v, float) and v > 0) for v in values):
                raise ValueError(f"{name} must hold positive numbers, got {values!r}")

    def psi_settings(self) -> RiskySettings:
        """The settings ``choose_psis`` reads (one target: the default)."""
        return RiskySettings(
            envs=self.games,
            sweep_env=self.sweep_game,
            targets=(TARGET,),
            psi_grid=self.psi_grid,
            seeds=self.seeds,
            sweep_seeds=self.sweep_seeds,
            steps=self.steps,
            tolerance=self.tolerance,
            eval_episodes=self.eval_episodes,
        )


# -- the sweep files ---------------------------------------------------------------------------


def tuning_text(settings: MinatarSettings) -> str:
    """Stage 0's sweep file (TOML): PPOC on the sweep game over the tuning grid."""
    s = settings
    lines = [
        "# Safe-PPOC on MinAtar, stage 0: the tuning (written by safeoc reproduce minatar)",
        'trainer = "deep"',
        'name = "minatar_tuning"',
        f"seeds = {list(range(s.tuning_seeds))}",
        "eval_episodes = 0",
        "",
        "[base]",
        f"env = {json.dumps(s.sweep_game)}",
        *[f"{k} = {json.dumps(v)}" for k, v in BASE.items()],
        "n_options = 2",
        "psi = 0.0",
        f"total_steps = {s.tuning_steps}",
        "",
        "[grid]",
        f"learning_rate = {list(s.learning_rates)}",
        f"ent_coef = {list(s.ent_coefs)}",
    ]
    return "\n".join(lines) + "\n"


def entry(env: str, options: int, psi: float, seeds: range) -> dict[str, Any]:
    return {"env": env, "n_options": options, "psi": float(psi), "seeds": list(seeds)}


def stage_runs(settings: MinatarSettings, psi_star: float | None) -> list[dict[str, Any]]:
    """The ``[[runs]]`` entries of stage 1 (``psi_star`` None) or of stage 2, in start order."""
    s = settings
    sweep = range(s.sweep_seeds)
    runs = [entry(s.sweep_game, 2, 0.0, sweep)]
    runs += [entry(s.sweep_game, 2, psi, sweep) for psi in s.psi_grid]
    if psi_star is None:
        return runs
    for game in s.games:
        first = s.sweep_seeds if game == s.sweep_game else 0
        runs.append(entry(game, 1, 0.0, range(s.seeds)))
        runs.append(entry(game, 2, 0.0, range(first, s.seeds)))
        done = first if psi_star in s.psi_grid else 0
        runs.append(entry(game, 2, psi_star, range(done, s.seeds)))
    return [r for r in runs if r["seeds"]]


def stage_text(
    settings: MinatarSettings, tuned: tuple[float, float], psi_star: float | None
) -> str:
    """The sweep file of stage 1 or 2 (TOML), with the tuned learning rate and entropy bonus."""
    stage = 1 if psi_star is None else 2
    lines = [
        f"# Safe-PPOC on MinAtar, stage {stage} (written by safeoc reproduce minatar)",
        'trainer = "deep"',
        'name = "minatar"',
        f"eval_episodes = {settings.eval_episodes}",
        "",
        "[base]",
        *[f"{k} = {json.dumps(v)}" for k, v in BASE.items()],
        f"learning_rate = {tuned[0]!r}",
        f"ent_coef = {tuned[1]!r}",
        f"total_steps = {settings.steps}",
    ]
    for run in stage_runs(settings, psi_star):
        lines += ["", "[[runs]]"] + [f"{k} = {json.dumps(v)}" for k, v in run.items()]
    return "\n".join(lines) + "\n"


def check_stage_files(settings: MinatarSettings) -> None:
    """Build and check (``load_sweep``) every sweep file the experiment can write: stage 0,
    stage 1 and stage 2 with each psi of the grid as psi* (the tuned pair's values do not change
    what is checked: the grid's first), so that a setting no run accepts stops the command
    before stage 0 trains anything, not hours later. Raises the sweep's ``SweepError``."""
    from safeoc.experiments.sweeps import SweepError, load_sweep

    pair = (settings.learning_rates[0], settings.ent_coefs[0])
    texts = [(STAGE_FILES[0], tuning_text(settings))]
    texts += [(STAGE_FILES[1], stage_text(settings, pair, None))]
    texts += [(STAGE_FILES[2], stage_text(settings, pair, psi)) for psi in settings.psi_grid]
    with tempfile.TemporaryDirectory() as scratch:
        for name, text in texts:
            path = Path(scratch) / name
            path.write_text(text)
            try:
                load_sweep(path, Path(scratch) / "runs")
            except SweepError as err:
                raise SweepError(str(err).replace(str(path), name)) from None


# -- the rules ---------------------------------------------------------------------------------


def distance_to_reference(pair: tuple[float, float]) -> float:
    """How far a (learning rate, entropy bonus) pair is from Pgx's, in decades."""
    return sum(abs(math.log10(x / r)) for x, r in zip(pair, REFERENCE, strict=True))


def choose_tuning(rows: list[dict[str, Any]], settings: MinatarSettings) -> dict[str, Any]:
    """The tuned pair: the (learning_rate, ent_coef) of the grid with the highest mean final
    return over the tuning seeds; a tie goes to the pair nearer ``REFERENCE``
    (``distance_to_reference``), then to the smaller learning rate, then to the smaller entropy
    bonus. ``rows``: one per finished tuning run, with ``learning_rate``, ``ent_coef``, ``seed``
    and ``final_return``; ``ValueError`` while a pair misses a seed or has one twice."""
    seeds = list(range(settings.tuning_seeds))
    means: dict[tuple[float, float], float] = {}
    for lr in settings.learning_rates:
        for ent in settings.ent_coefs:
            found = [
                r
                for r in rows
                if r["learning_rate"] == lr and r["ent_coef"] == ent and r["seed"] in seeds
            ]
            found_seeds = sorted(r["seed"] for r in found)
            if found_seeds != seeds:
                raise ValueError(
                    f"the tuning is not finished: lr {lr}, entropy {ent} has seeds "
                    f"{found_seeds} of {seeds}"
                )
            means[lr, ent] = float(np.mean([r["final_return"] for r in found]))
    best = max(
        means,
        key=lambda pair: (means[pair], -distance_to_reference(pair), -pair[0], -pair[1]),
    )
    return {
        "learning_rate": best[0],
        "ent_coef": best[1],
        "mean_final_return": {f"{lr} {ent}": m for (lr, ent), m in means.items()},
    }


def tuning_rows(folder: Path) -> list[dict[str, Any]]:
    """The finished tuning runs in ``folder`` as the rows ``choose_tuning`` reads (a
    ``ValueError`` naming both folders where two share a learning rate, entropy bonus and
    seed)."""
    rows, keyed = [], []
    for path in sorted(folder.iterdir()) if folder.is_dir() else []:
        run = RunFolder(path)
        if not path.is_dir() or not run.is_finished():
            continue
        cfg = run.read_settings()
        row = {
            "learning_rate": float(cfg["learning_rate"]),
            "ent_coef": float(cfg["ent_coef"]),
            "seed": int(cfg["seed"]),
            "final_return": deep_final_return(run.read_progress()["episodic_return"]),
        }
        rows.append(row)
        keyed.append(
            (
                ("lr", row["learning_rate"], "entropy", row["ent_coef"], "seed", row["seed"]),
                path.name,
            )
        )
    refuse_two_runs_of_one_setting(folder, keyed)
    return rows


# -- reading runs and the summary --------------------------------------------------------------


@dataclass(frozen=True)
class MinatarRun(RiskyRun):
    """A finished run of stage 1 or 2 (``RiskyRun``'s fields and the number of options)."""

    n_options: int = 2

    @property
    def arm(self) -> str:
        if self.n_options == 1:
            return PPO
        return PPOC if self.psi == 0 else SAFE


def read_runs(runs_dir: Path) -> list[MinatarRun]:
    out = []
    for path in sorted(runs_dir.iterdir()) if runs_dir.is_dir() else []:
        run = read_run(path) if path.is_dir() else None
        if run is not None:
            options = int(RunFolder(path).read_settings()["n_options"])
            out.append(MinatarRun(**{**run.__dict__, "n_options": options}))
    keyed = [
        ((r.env, "options", r.n_options, "psi", r.psi, r.target, "seed", r.seed), r.name)
        for r in out
    ]
    refuse_two_runs_of_one_setting(runs_dir, keyed)
    return out


def psi_rows(runs: list[MinatarRun]) -> list[dict[str, Any]]:
    """The rows ``choose_psis`` reads: the runs with 2 options (PPO's psi is 0 too)."""
    return result_rows([r for r in runs if r.n_options == 2])


def psi_star_or_none(runs: list[MinatarRun], settings: MinatarSettings) -> dict[str, Any] | None:
    try:
        return choose_psis(psi_rows(runs), settings.psi_settings())
    except ValueError:
        return None


def claims_of(safe: list[MinatarRun], ppoc: list[MinatarRun], seed: int) -> dict[str, Any]:
    """Safe-PPOC against PPOC on one game: the comparison and the verdicts of the stated claims
    (higher CVaR_10%, lower per-episode std, at a mean return ratio of at least 0.9)."""
    c = compare(safe, ppoc, seed)
    c.pop("penalty_difference")
    c.pop("penalty_difference_ci95")
    ratio = c["return_ratio"]
    c["verdicts"] = {
        "higher CVaR_10%": verdict(c["cvar_difference_ci95"], None, 0.0, ratio),
        "lower per-episode std": verdict(c["std_ratio_ci95"], 1.0, None, ratio),
    }
    return c


def arm_stats(group: list[MinatarRun]) -> dict[str, Any]:
    """``group_stats`` without penalty events (MinAtar has none), with the spread over seeds of
    the final return and of the evaluation's mean return (sample std)."""
    g = group_stats(group)
    g.pop("penalties")
    for key in ("final_return", "eval_mean"):
        values = g[key]["per_seed"]
        g[key]["seed_std"] = float(np.std(values, ddof=1)) if len(values) > 1 else float("nan")
    return g


def tuning_or_none(rows: list[dict[str, Any]], settings: MinatarSettings) -> dict[str, Any] | None:
    try:
        return choose_tuning(rows, settings)
    except ValueError:
        return None


def summarise(
    runs: list[MinatarRun], tuned_rows: list[dict[str, Any]], settings: MinatarSettings
) -> dict[str, Any]:
    """Everything the report shows, from the finished runs (stages 1-2 and the tuning)."""
    tuning = tuning_or_none(tuned_rows, settings)
    rule = psi_star_or_none(runs, settings)
    psi_star = rule["targets"][TARGET]["psi_star"] if rule else None
    out: dict[str, Any] = {
        "settings": asdict(settings),
        "tuning": tuning,
        "psi_rule": rule,
        "psi_sweep": {},
        "games": {},
    }
    sweep_runs = [
        r
        for r in runs
        if r.env == settings.sweep_game and r.n_options == 2 and r.seed < settings.sweep_seeds
    ]
    for psi in (0.0, *settings.psi_grid):
        chosen = sorted((r for r in sweep_runs if r.psi == psi), key=lambda r: r.seed)
        if chosen:
            key = PPOC if psi == 0 else TARGET
            out["psi_sweep"].setdefault(key, {})[str(psi)] = arm_stats(chosen)
    for k, game in enumerate(settings.games):
        mine = [r for r in runs if r.env == game and r.seed < settings.seeds]
        arms = {
            PPO: [r for r in mine if r.arm == PPO],
            PPOC: [r for r in mine if r.arm == PPOC],
            SAFE: [r for r in mine if r.arm == SAFE and r.psi == psi_star],
        }
        arms = {name: sorted(g, key=lambda r: r.seed) for name, g in arms.items() if g}
        entry: dict[str, Any] = {"arms": {n: arm_stats(g) for n, g in arms.items()}}
        entry["curves"] = {n: learning_curve(g) for n, g in arms.items()}
        evaluated = {n: [r for r in g if np.isfinite(r.eval_mean)] for n, g in arms.items()}
        counts = {n: len(evaluated.get(n, [])) for n in (SAFE, PPOC)}
        if all(count == settings.seeds for count in counts.values()):
            entry["claims"] = claims_of(evaluated[SAFE], evaluated[PPOC], seed=k)
        else:
            entry["claims"] = {"unfinished": counts}
        out["games"][game] = entry
    planned_tuning = {
        (lr, ent, seed)
        for lr in settings.learning_rates
        for ent in settings.ent_coefs
        for seed in range(settings.tuning_seeds)
    }
    planned = {
        (r["env"], r["n_options"], r["psi"], seed)
        for r in stage_runs(settings, psi_star)
        for seed in r["seeds"]
    }
    tuned = {(r["learning_rate"], r["ent_coef"], r["seed"]) for r in tuned_rows}
    finished = {(r.env, r.n_options, r.psi, r.seed) for r in runs}
    out["runs_finished"] = len(planned_tuning & tuned) + len(planned & finished)
    out["runs_planned"] = len(planned_tuning) + len(planned)
    return out


# -- the report --------------------------------------------------------------------------------


def render_report(summary: dict[str, Any]) -> str:
    """report.md from the summary."""
    s = summary["settings"]
    lines = [
        "# Safe-PPOC on MinAtar",
        "",
        f"PPO (1 option), PPOC (psi 0) and Safe-PPOC (the `{TARGET}` variance target) on "
        f"{', '.join(s['games'])}: {s['seeds']} seeds of {s['steps']:,} steps per arm, MinAtar's "
        "network in each trunk, each final policy evaluated over "
        f"{s['eval_episodes']} stochastic episodes. The rules (the tuning, psi* and the claims) "
        'were written in docs/deep.md ("MinAtar\'s games") and '
        "`examples/sweeps/minatar_tuning.toml` before any run; `safeoc reproduce minatar --out "
        "results/minatar --report-only` rebuilds this report from the committed runs.",
        "",
        f"**Runs finished: {summary['runs_finished']} of {summary['runs_planned']}**"
        + ("." if summary["psi_rule"] else " (stage 2 not planned yet)."),
        "",
        "## The tuning (PPOC, psi 0)",
        "",
    ]
    tuning = summary["tuning"]
    if tuning is None:
        lines += ["Unfinished: the learning rate and entropy bonus are not chosen yet.", ""]
    else:
        lines += ["| learning rate, entropy bonus | mean final return |", "|---|---|"]
        lines += [f"| {k} | {number(v)} |" for k, v in tuning["mean_final_return"].items()]
        lines += [
            "",
            f"Chosen: learning rate **{tuning['learning_rate']}**, entropy bonus "
            f"**{tuning['ent_coef']}**.",
            "",
        ]
    lines += psi_lines(summary)
    lines += games_figure_lines(summary)
    for game, entry in summary["games"].items():
        lines += game_lines(game, entry)
        if game == s["sweep_game"] and entry["arms"]:
            lines += [sweep_game_note(s["sweep_seeds"], s["tuning_seeds"]), ""]
    lines += arm_check_lines(summary.get("arm_checks", []))
    rechecks = summary.get("arm_rechecks", [])
    if rechecks:
        heading = f"{HEADING}, again with {rechecks[0]['rollouts']} roll-outs per state"
        lines += arm_check_lines(rechecks, RECHECKS_DIR, heading, RECHECK_NOTE)
    return "\n".join(lines)


GAMES_FIGURE = "risk_return_games.png"
RECHECKS_DIR = "arm_rechecks"
RECHECK_NOTE = (
    "The same checks on the same states, each with more roll-outs (added on 2026-12-21, after "
    "the first check above was filed): at 50 roll-outs per state (the first checks' default) "
    "the Monte Carlo variance is itself "
    "noisy enough to put even an exact variance head outside a factor 2 at 11% of the states "
    "for a Bernoulli(0.1) reward and at 40% for lognormal returns "
    "(`python benchmarks/oracle_noise.py`), so the 70% of the verdict can fail for the "
    "oracle's noise rather than the critic's error."
)


def games_figure_lines(summary: dict[str, Any]) -> list[str]:
    """The section of the arms' risk-return figure, where a game has finished runs."""
    if not any(entry["arms"] for entry in summary["games"].values()):
        return []
    return [
        "## Risk and return on each game",
        "",
        f"![each seed's final policy, per game]({GAMES_FIGURE})",
        "",
        "Each small point is one seed's final policy (its evaluation's mean return against its "
        "per-episode std), each large one an arm's means over its seeds.",
        "",
    ]


def sweep_game_note(sweep_seeds: int, tuning_seeds: int) -> str:
    """The caveat of the sweep game's claims (the psi rule reuses the sweep's seeds)."""
    return (
        f"The runs of PPOC and Safe-PPOC on {seeds_text(sweep_seeds)} of this game are the psi "
        "sweep's, on which psi* was chosen, which favours Safe-PPOC here; the learning rate and "
        f"entropy bonus of every arm were tuned on PPOC over {seeds_text(tuning_seeds)} "
        "of this game (runs of their own, not reused). The other games' claims rest on seeds no "
        "choice was made on."
    )


def stats_row(name: str, g: dict[str, Any]) -> str:
    """One arm's row; the final return of each seed, in the order of the seeds, shows a seed
    that collapsed, which the mean and the std over seeds blur."""
    per_seed = ", ".join(number(v) for v in g["final_return"]["per_seed"])
    return (
        f"| {name} | {g['psi']} | {len(g['seeds'])} | {number(g['final_return']['mean'])} | "
        f"{number(g['final_return']['seed_std'])} | {per_seed} | "
        f"{number(g['eval_mean']['mean'])} | {number(g['eval_std']['mean'])} | "
        f"{number(g['eval_cvar']['mean'])} |"
    )


TABLE_HEAD = [
    "| arm | psi | seeds | final return | its std over seeds | per seed | eval return "
    "| per-episode std | CVaR_10% |",
    "|---|---|---|---|---|---|---|---|---|",
]


def psi_lines(summary: dict[str, Any]) -> list[str]:
    s, rule = summary["settings"], summary["psi_rule"]
    lines = [
        f"## psi* ({s['sweep_game']}, {seeds_text(s['sweep_seeds'])})",
        "",
        f"The largest psi whose mean final return is at least {s['tolerance']:.0%} of PPOC's on "
        "the same seeds.",
        "",
    ]
    if summary["psi_sweep"]:
        lines += ["![risk and return of the psi sweep](risk_return.png)", "", *TABLE_HEAD]
        for key, by_psi in summary["psi_sweep"].items():
            for _, g in sorted(by_psi.items(), key=lambda kv: float(kv[0])):
                lines.append(stats_row(SAFE if key == TARGET else key, g))
        lines.append("")
    if rule is None:
        return [*lines, "The sweep is unfinished: psi* is not chosen yet.", ""]
    t = rule["targets"][TARGET]
    note = " (no psi reaches the bar: the smallest of the grid)" if t["no_psi_within_bar"] else ""
    return [
        *lines,
        f"The bar: {number(rule['bar'])} (PPOC {number(rule['ppoc_mean_final_return'])}); "
        f"**psi* = {t['psi_star']}**{note}.",
        "",
    ]


def game_lines(game: str, entry: dict[str, Any]) -> list[str]:
    lines = [f"## {game}", ""]
    if not entry["arms"]:
        return [*lines, "No run of this game has finished yet.", ""]
    lines += [f"![{game}]({figure_name(game)})", "", *TABLE_HEAD]
    lines += [stats_row(name, g) for name, g in entry["arms"].items()]
    lines.append("")
    c = entry["claims"]
    if "unfinished" in c:
        counts = ", ".join(f"{k} {v} evaluated seeds" for k, v in c["unfinished"].items())
        return [*lines, f"**{SAFE} vs {PPOC}**: unfinished ({counts}).", ""]
    return [
        *lines,
        f"**{SAFE} vs {PPOC}**: CVaR_10% difference {number(c['cvar_difference'])} "
        f"{interval(c['cvar_difference_ci95'], 1)}; per-episode std ratio "
        f"{number(c['std_ratio'], 3)} {interval(c['std_ratio_ci95'], 3)}; mean return ratio "
        f"{number(c['return_ratio'], 3)} {interval(c['return_ratio_ci95'], 3)}.",
        "",
        "| claim | verdict |",
        "|---|---|",
        *[f"| {claim} | {v} |" for claim, v in c["verdicts"].items()],
        "",
    ]


def checked_runs(runs: list[MinatarRun], settings: MinatarSettings, psi_star: float) -> list[str]:
    """The runs the oracle checks: seed 0 of Safe-PPOC at ``psi_star`` on each game."""
    return [
        r.name
        for game in settings.games
        for r in runs
        if (r.env, r.arm, r.psi, r.seed) == (game, SAFE, psi_star, 0)
    ]


def report_minatar(out: Path, settings: MinatarSettings) -> dict[str, Any]:
    """Summary, figures and report from the finished runs in ``out/runs`` and ``out/tuning``
    and the oracle's checks filed in ``out/arm_checks``."""
    runs = read_runs(out / "runs")
    summary = summarise(runs, tuning_rows(out / "tuning"), settings)
    psi_star = summary["psi_rule"]["targets"][TARGET]["psi_star"] if summary["psi_rule"] else None
    checked = set(checked_runs(runs, settings, psi_star)) if psi_star is not None else set()
    chosen = [r for r in runs if r.name in checked]
    summary["arm_checks"] = arm_check_rows(out, chosen, settings.games, TARGET)
    summary["arm_rechecks"] = arm_check_rows(out, chosen, settings.games, TARGET, RECHECKS_DIR)
    curves = {game: entry["curves"] for game, entry in summary["games"].items()}
    arms = {game: entry["arms"] for game, entry in summary["games"].items()}
    if any(arms.values()):
        from safeoc.plotting.risky import save_arms_risk_return

        save_arms_risk_return(out / GAMES_FIGURE, arms)
    write_report_files(out, summary, curves, settings.sweep_game, render_report(summary))
    return summary


def reproduce_minatar(
    out: str | Path,
    settings: MinatarSettings,
    backend: str = "local",
    workers: int = 1,
    address: str | None = None,
    report_only: bool = False,
    echo: Any = print,
) -> dict[str, Any]:
    """The tuning, stage 1, the psi rule, stage 2 and the report (see the module docstring)."""
    from safeoc.experiments.sweeps import run_stage
    from safeoc.io import made_folder

    folder = Path(out)
    if report_only:
        if not (folder / "runs").is_dir() and not (folder / "tuning").is_dir():
            raise ValueError(f"{folder} holds no runs to report on")
        return report_minatar(folder, settings)

    def stage(index: int, text: str, runs_dir: Path) -> None:
        run_stage(folder / STAGE_FILES[index], text, runs_dir, backend, workers, address, echo)

    check_stage_files(settings)
    with made_folder(folder):
        pass
    stage(0, tuning_text(settings), folder / "tuning")
    tuning = choose_tuning(tuning_rows(folder / "tuning"), settings)
    tuned = (tuning["learning_rate"], tuning["ent_coef"])
    echo(f"tuned: learning rate {tuned[0]}, entropy bonus {tuned[1]}")
    stage(1, stage_text(settings, tuned, None), folder / "runs")
    rule = choose_psis(psi_rows(read_runs(folder / "runs")), settings.psi_settings())
    psi_star = float(rule["targets"][TARGET]["psi_star"])
    echo(f"psi* = {psi_star}")
    stage(2, stage_text(settings, tuned, psi_star), folder / "runs")
    checked = [
        folder / "runs" / name
        for name in checked_runs(read_runs(folder / "runs"), settings, psi_star)
    ]
    scratch = folder / RETRAINED_DIR
    states = settings.check_states
    check_arms(checked, folder, scratch, states, settings.check_rollouts, workers, echo)
    if settings.recheck_rollouts:
        rollouts = settings.recheck_rollouts
        check_arms(checked, folder, scratch, states, rollouts, workers, echo, RECHECKS_DIR)
    return report_minatar(folder, settings)
