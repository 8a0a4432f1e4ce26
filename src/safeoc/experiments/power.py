"""How many seeds an undecided claim needs: a power analysis on an experiment's pilot runs.

For each claim of an experiment whose verdict is "inconclusive", from the per-seed values of its
two arms in the experiment's ``summary.json`` (the pilot): arm a's values are changed to carry
an effect stated in advance (``stats.with_effect``: a relative change of the compared
statistic, 20% by default, in the claimed direction), and experiments of n seeds per arm are
simulated by drawing seeds with replacement from the two arms' values (their deviations scaled
so that each arm varies by its sample variance: ``stats.as_population``) and applying the claim's
own test (its 95% percentile bootstrap interval wholly on the claimed side of its bound,
``stats.decided_share``; the rules "holds" and "reproduced", whose p-value condition, where a
claim names one, is not simulated). The power at n is the share of simulated experiments the test
decides; the seeds needed are the fewest n from which the power stays at the target (80% by
default) up to the most seeds looked at (``stats.seeds_for_power``); the
false-positive rate at that n is the share decided when both arms are drawn from arm b's values
(no effect). Only the interval's side is simulated: a "holds" verdict's return condition is
a separate point condition, reported by the experiment itself (Colas, Sigaud and Oudeyer, 2018,
"How Many Random Seeds?", for the method). A "comparable" claim states no effect: the pilot's
values are taken as true and the seeds counted with which its rule decides (``comparable_power``).
Then every claim's final reading (``final_reading``, results/power_plan.md).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from safeoc.experiments.engine import STATISTICS
from safeoc.experiments.stats import (
    comparable_decided_share,
    decided_share,
    seeds_for_power,
    with_effect,
)
from safeoc.io import read_json, write_json, write_text

EFFECT_STATISTICS = ("mean_ratio", "mean_difference", "std_ratio")
# The verdict rules that decide by the side of the bound the interval lies on. "comparable"
# (the ratio at least a bound and its interval reaching 1) is an equivalence claim that more
# seeds do not decide by narrowing the interval; it is reported, not analysed.
SIDE_RULES = ("holds", "reproduced")


@dataclass(frozen=True)
class PowerSettings:
    """What the analysis assumes, stated before new runs: the effect (a relative change of the
    compared statistic), the target power, the most seeds per arm looked at, the simulated
    experiments per seed count and the bootstrap resamples of each one's interval."""

    effect: float = 0.2
    power: float = 0.8
    max_seeds: int = 100
    experiments: int = 500
    resamples: int = 1000
    seed: int = 0

    def check(self) -> None:
        if not 0 < self.effect < 1:
            raise ValueError(f"--effect must be in (0, 1), got {self.effect}")
        if not 0 < self.power < 1:
            raise ValueError(f"--power must be in (0, 1), got {self.power}")
        if self.max_seeds < 2 or self.experiments < 10 or self.resamples < 100:
            raise ValueError(
                "--max-seeds must be >= 2, --experiments >= 10 and --resamples >= 100, got "
                f"{self.max_seeds}, {self.experiments}, {self.resamples}"
            )


def undecided(exp: Any, summary: dict[str, Any]) -> list[dict[str, Any]]:
    """Every inconclusive claim of ``summary``, with its task, pair, statistic and the two
    arms' finite per-seed values of the compared metric."""
    claims = {c.name: c for c in exp.claims}
    found = []
    for task, t in summary["tasks"].items():
        for pair, c in t["pairs"].items():
            a, b = pair.split(" vs ")
            for name, verdict in c.get("verdicts", {}).items():
                if verdict != "inconclusive":
                    continue
                claim = claims[name]
                metric, statistic, _ = exp.comparisons[claim.comparison]
                values = [
                    np.array(t["arms"][arm][metric]["per_seed"], dtype=float) for arm in (a, b)
                ]
                found.append(
                    {
                        "task": task,
                        "pair": pair,
                        "claim": name,
                        "statistic": statistic,
                        "side": claim.side,
                        "bound": claim.bound,
                        "rule": claim.rule,
                        "test": claim.test,
                        "value": c.get(claim.comparison),
                        "interval": c.get(claim.comparison + "_ci95"),
                        "pilot": [v[np.isfinite(v)] for v in values],
                    }
                )
    return found


def unanalysed_why(claim: dict[str, Any]) -> str | None:
    """Why a claim has no analysis of seeds: its rule does not decide by the side of a bound,
    or, for a comparable claim whose ratio lies between its bound and 1, that more seeds do
    not decide it (its interval reaches 1 less often as it narrows; the rule's "reproduced"
    needs it to); None for a claim that is analysed."""
    value = claim.get("value")
    if claim["rule"] == "comparable" and value is not None and claim["bound"] <= value < 1:
        return (
            f"its ratio {value:.3f} lies between {claim['bound']:g} and 1: the comparable rule "
            "decides it only while its interval still reaches 1, so more seeds do not"
        )
    if claim["rule"] == "comparable" or claim["rule"] in SIDE_RULES:
        return None
    return f"the {claim['rule']} rule is not analysed"


def claim_power(claim: dict[str, Any], settings: PowerSettings) -> dict[str, Any]:
    """The seeds one undecided claim needs (``seeds_for_power``), the power at them and at the
    pilot's seeds, and the false-positive rate at the seeds needed (or at ``max_seeds``)."""
    a, b = claim["pilot"]
    row = {k: claim[k] for k in ("task", "pair", "claim", "statistic", "side", "bound")}
    row["pilot_seeds"] = [len(a), len(b)]
    if claim.get("test") and claim["rule"] == "reproduced":  # the rule that asks for it
        row["p_value_not_simulated"] = claim["test"]
    why = unanalysed_why(claim)
    if why is not None:
        return row | {"seeds_needed": None, "why": why}
    if claim["rule"] == "comparable":
        return row | comparable_power(claim, settings)
    if claim["statistic"] not in EFFECT_STATISTICS or min(len(a), len(b)) < 2:
        return row | {"seeds_needed": None, "why": "no effect size for this statistic or pilot"}
    no_change = 0.0 if claim["statistic"] == "mean_difference" else 1.0
    if claim["bound"] != no_change:
        return row | {
            "seeds_needed": None,
            "why": f"the effect is a change from {no_change:g}, this claim's bound "
            f"{claim['bound']:g}",
        }
    function = STATISTICS[claim["statistic"]][0]
    shifted = with_effect(a, b, claim["statistic"], claim["side"], settings.effect)
    s = settings

    def share(x: np.ndarray, n: int) -> float:
        return decided_share(
            x, b, n, function, claim["side"], claim["bound"], s.experiments, s.resamples, s.seed
        )

    needed, power = seeds_for_power(lambda n: share(shifted, n), s.power, s.max_seeds)
    at = needed if needed is not None else s.max_seeds
    pilot = share(shifted, min(len(a), len(b)))
    effect_at = effect_value(claim["statistic"], claim["side"], s.effect, b)
    return row | {
        "seeds_needed": needed,
        "power_at_needed": power,
        "power_at_pilot": pilot,
        "false_positive_rate": share(b, at),
        "false_positive_at": at,
        "effect_at": effect_at,
        "interval_reaches_effect": reaches(claim.get("interval"), claim["side"], effect_at),
        "reading": reading(pilot, needed, s),
    }


def effect_value(statistic: str, side: str, effect: float, b: np.ndarray) -> float:
    """The compared statistic's value at the stated effect (``stats.with_effect``): 1 -/+
    ``effect`` for a ratio, -/+ ``effect`` |mean(b)| for a difference ("below"/"above")."""
    sign = -1.0 if side == "below" else 1.0
    if statistic == "mean_difference":
        return sign * effect * abs(float(np.mean(b)))
    return 1.0 + sign * effect


def reaches(interval: list[float] | None, side: str, effect_at: float) -> bool | None:
    """Whether a 95% interval still holds the stated effect (or one beyond it, on the claimed
    side): then the data do not exclude an effect of that size; None without an interval."""
    if interval is None:
        return None
    low, high = interval
    return bool(low <= effect_at) if side == "below" else bool(high >= effect_at)


def comparable_power(claim: dict[str, Any], s: PowerSettings) -> dict[str, Any]:
    """An inconclusive comparable claim whose ratio lies below its bound (its interval reaching
    above it): no effect is stated (the rule asks whether the arms are alike), so the pilot's
    own values are taken as the truth, and the seeds needed are the fewest with which its rule
    decides as that truth says ("not reproduced": its interval wholly below the bound) with
    probability ``s.power``; a simulated "reproduced" is an error there, not power."""
    a, b = claim["pilot"]
    if claim["statistic"] != "mean_ratio" or min(len(a), len(b)) < 2:
        return {"seeds_needed": None, "why": "no analysis for this statistic or pilot"}
    function = STATISTICS["mean_ratio"][0]
    below = function(a, b) < claim["bound"]  # the pilot's truth: "not reproduced" is right

    def share(n: int) -> float:
        return comparable_decided_share(
            a, b, n, function, claim["bound"], s.experiments, s.resamples, s.seed, below
        )

    needed, power = seeds_for_power(share, s.power, s.max_seeds)
    pilot = share(min(len(a), len(b)))
    return {
        "seeds_needed": needed,
        "power_at_needed": power,
        "power_at_pilot": pilot,
        "equivalence": True,
        "reading": "the pilot's values taken as true: "
        + (
            f"its rule decides so with {s.power:.0%} probability from {needed} seeds per arm"
            if needed is not None
            else f"its rule decides so in {power:.0%} of experiments at {s.max_seeds} seeds per arm"
        ),
    }


def reading(pilot_power: float, needed: int | None, s: PowerSettings) -> str:
    """What an undecided claim's analysis says: its seeds had the target power for the stated
    effect (which does not exclude a smaller one), or the seeds per arm below which the claim
    stays undecidable."""
    if pilot_power >= s.power and needed is not None:
        return (
            f"its seeds had {s.power:.0%} power for a {s.effect:.0%} effect (a smaller one is "
            "not excluded)"
        )
    if needed is None:
        return f"undecidable with up to {s.max_seeds} seeds per arm"
    return f"undecidable below {needed} seeds per arm"


HOLDS = ("holds", "reproduced")
DOES_NOT_HOLD = ("is contradicted", "not reproduced")


def final_reading(verdict: str, row: dict[str, Any] | None, s: PowerSettings) -> str:
    """A claim's reading (results/power_plan.md): a deciding verdict as "holds" (kept as "holds
    at a return cost" where the verdict says so) or "does not hold"; an inconclusive claim "does
    not hold at a 20% effect" where its seeds had the target power for the stated effect (and
    ``max_seeds`` have it too: see ``seeds_for_power``), said with a caveat where its interval
    still reaches that effect, and "undecided" instead where the claim's rule asks for a
    p-value too (whose power is then only bounded by the interval's), else "undecidable below
    N seeds per arm" (N from ``row``, its analysis), or "undecided (why)" where its analysis
    gives no power (e.g. its rule)."""
    if verdict == "holds at a return cost":
        return verdict
    if verdict in HOLDS:
        return "holds"
    if verdict in DOES_NOT_HOLD:
        return "does not hold"
    if row is None or "why" in row:
        return f"undecided ({row['why'] if row else 'not analysed'})"
    has_power = row["power_at_pilot"] >= s.power and row["seeds_needed"] is not None
    if has_power and row.get("p_value_not_simulated"):
        return (
            f"undecided (its power for a {s.effect:.0%} effect is at most the interval's: its "
            f"{row['p_value_not_simulated']} condition is not simulated)"
        )
    if has_power and not row.get("equivalence"):
        caveat = f" (its 95% interval still reaches a {s.effect:.0%} effect)"
        return f"does not hold at a {s.effect:.0%} effect" + (
            caveat if row.get("interval_reaches_effect") else ""
        )
    if row["seeds_needed"] is None:
        return f"undecidable with up to {s.max_seeds} seeds per arm"
    return f"undecidable below {row['seeds_needed']} seeds per arm"


def every_claim(
    summary: dict[str, Any], rows: list[dict[str, Any]], s: PowerSettings
) -> list[dict[str, Any]]:
    """Every claim of every finished pair: its task, pair, seeds, verdict and final reading."""
    analysed = {(r["task"], r["pair"], r["claim"]): r for r in rows}
    out = []
    for task, t in summary["tasks"].items():
        for pair, c in t["pairs"].items():
            seeds = [len(t["arms"][arm]["seeds"]) for arm in pair.split(" vs ")]
            for claim, verdict in c.get("verdicts", {}).items():
                row = analysed.get((task, pair, claim))
                out.append(
                    {
                        "task": task,
                        "pair": pair,
                        "claim": claim,
                        "seeds": seeds,
                        "verdict": verdict,
                        "reading": final_reading(verdict, row, s),
                    }
                )
    return out


def power_analysis(
    exp: Any, out: Path, settings: PowerSettings, echo: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """The analysis of every undecided claim of the experiment whose report is in ``out``
    (``summary.json``); written to ``out/power.json`` and ``out/power.md`` once every claim is
    analysed, each claim's line given to ``echo`` as it is."""
    settings.check()
    path = out / "summary.json"
    if not path.is_file():
        raise ValueError(f"{out} holds no summary.json: run safeoc reproduce {exp.name} first")
    summary = read_json(path)
    found = summary.get("experiment") if isinstance(summary, dict) else None
    if found != exp.name:
        which = f" but of experiment {found!r}" if found else ""
        raise ValueError(f"{path} is not the report of experiment {exp.name!r}{which}")
    unfinished = [
        f"{task}: {pair}"
        for task, t in summary["tasks"].items()
        for pair, c in t["pairs"].items()
        if "unfinished" in c
    ]
    if unfinished:
        raise ValueError(
            f"{exp.name} has unfinished pairs ({'; '.join(unfinished)}): nothing is analysed "
            f"until every seed has finished, and {out / 'power.md'} is left as it is"
        )
    claims, rows = undecided(exp, summary), []
    for k, claim in enumerate(claims, 1):
        rows.append(claim_power(claim, settings))
        if echo is not None:
            r = rows[-1]
            said = r.get("why") or r["reading"]
            echo(f"[{k}/{len(claims)}] {r['task']} {r['pair']}: {r['claim']}: {said}")
    readings = every_claim(summary, rows, settings)
    result = {
        "experiment": exp.name,
        "settings": asdict(settings),
        "claims": rows,
        "readings": readings,
    }
    write_json(out / "power.json", result)
    write_text(out / "power.md", power_markdown(exp.name, settings, rows, readings))
    return result


def power_markdown(
    name: str, settings: PowerSettings, rows: list[dict[str, Any]], readings: list[dict[str, Any]]
) -> str:
    """The analysis as a report: the assumptions, one table row per undecided claim, then
    every claim's final reading."""
    s = settings
    lines = [
        f"# Power analysis of {name}'s undecided claims",
        "",
        f"Effect stated in advance: a {s.effect:.0%} change of the compared statistic in the "
        f"claimed direction; target power {s.power:.0%}; each seed count judged by "
        f"{s.experiments} simulated experiments, their seeds drawn from the pilot's per-seed "
        "values with each arm's spread scaled to its sample variance, each interval from "
        f"{s.resamples} bootstrap "
        f"resamples (seed {s.seed}); at most {s.max_seeds} seeds per arm "
        "(`safeoc power`, docs/experiments.md).",
        "",
        "| task | pair | claim | pilot seeds (a, b) | power at the pilot's seeds | seeds per arm "
        "needed | power there | false-positive rate there | reading |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        head = f"| {r['task']} | {r['pair']} | {r['claim']} |"
        if "why" in r:
            lines.append(f"{head} - | - | - | - | - | {r['why']} |")
            continue
        needed = r["seeds_needed"]
        need_text = str(needed) if needed is not None else f"more than {s.max_seeds}"
        false_positives = (
            "- (no effect is stated)"
            if r.get("equivalence")
            else f"{r['false_positive_rate']:.3f} (at {r['false_positive_at']})"
        )
        lines.append(
            f"{head} {r['pilot_seeds'][0]}, {r['pilot_seeds'][1]} | {r['power_at_pilot']:.2f} | "
            f"{need_text} | {r['power_at_needed']:.2f} | {false_positives} | {r['reading']} |"
        )
    if not rows:
        lines.append("| - | - | no undecided claim | - | - | - | - | - | - |")
    lines += [
        "",
        "## Every claim's reading",
        "",
        "A deciding verdict reads *holds* (*holds at a return cost* where the verdict says so) "
        f"or *does not hold*; an inconclusive claim *does not hold at a {s.effect:.0%} effect* "
        f"where its seeds had {s.power:.0%} power for that effect (a smaller one is not "
        "excluded; where its 95% interval still reaches the effect, the reading says so), else "
        "*undecidable below N seeds per arm* (results/power_plan.md).",
        "",
        "| task | pair | claim | seeds (a, b) | verdict | reading |",
        "|---|---|---|---|---|---|",
    ]
    for r in readings:
        lines.append(
            f"| {r['task']} | {r['pair']} | {r['claim']} | {r['seeds'][0]}, {r['seeds'][1]} | "
            f"{r['verdict']} | **{r['reading']}** |"
        )
    return "\n".join(lines) + "\n"
