"""The field's aggregate measures of a deep experiment's pairs (Agarwal et al., 2021, "Deep
Reinforcement Learning at the Edge of the Statistical Precipice"; rliable's definitions, in
``experiments.stats``): per task and across tasks, the interquartile mean of arm a's normalised
scores and the probability that a run of arm a is better than a run of arm b, each with its
stratified bootstrap interval; and the performance profiles of every arm of the pairs.

The metrics are those a claim compares through a mean (a ``mean_ratio`` or ``mean_difference``
comparison) and the return condition's; "better" is the claim's side ("below": lower), the
return's is higher. A run's score is its value normalised by arm b's mean on the same task,
``1 + (x - m_b) / |m_b|`` (b's mean scores 1; a larger value a larger score), undefined where
``m_b`` is 0. They describe; no verdict rests on them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safeoc.experiments.stats import (
    iqm_across_tasks,
    performance_profile,
    probability_of_improvement,
    profile_band,
    stratified_interval,
)

# An experiment (``engine.Experiment``, whose module imports this one): its claims,
# comparisons, pairs, tasks and resamples.
Experiment = Any

MEAN_STATISTICS = ("mean_ratio", "mean_difference")
AGGREGATE_SEED = 0
PROFILE_FIGURE = "performance_profiles.png"
PROFILE_POINTS = 101


def aggregated_metrics(exp: Experiment) -> dict[str, str]:
    """metric -> "higher" or "lower" (which is better), in the order of the claims, then the
    return conditions' metrics (higher)."""
    out: dict[str, str] = {}
    for claim in exp.claims:
        metric, statistic, _ = exp.comparisons[claim.comparison]
        if statistic in MEAN_STATISTICS:
            out.setdefault(metric, "lower" if claim.side == "below" else "higher")
    for claim in exp.claims:
        if claim.return_comparison in exp.comparisons:
            metric, statistic, _ = exp.comparisons[claim.return_comparison]
            if statistic in MEAN_STATISTICS:
                out.setdefault(metric, "higher")
    return out


def normalised(values: list[float], reference: list[float]) -> np.ndarray | None:
    """``1 + (x - m) / |m|`` for every x of ``values``, m the mean of ``reference``; None
    where m is 0 or not finite."""
    m = float(np.mean(reference))
    if m == 0 or not np.isfinite(m):
        return None
    return 1 + (np.asarray(values, dtype=float) - m) / abs(m)


def oriented(scores: list[np.ndarray], better: str) -> list[np.ndarray]:
    """Scores turned so that larger is better (for the probability of improvement)."""
    return scores if better == "higher" else [-s for s in scores]


def aggregate(
    a: list[np.ndarray], b: list[np.ndarray], better: str, resamples: int, seed: int
) -> dict[str, Any]:
    """IQM of a's scores (one array per task) and P(a better than b), each with its 95%
    stratified bootstrap interval (b's runs resampled too, independently, for the latter)."""

    def poi(x: list[np.ndarray], y: list[np.ndarray]) -> Any:
        return probability_of_improvement(oriented(x, better), oriented(y, better))

    return {
        "iqm": float(iqm_across_tasks(a)),
        "iqm_ci95": stratified_interval([a], iqm_across_tasks, resamples, seed),
        "poi": float(poi(a, b)),
        "poi_ci95": stratified_interval([a, b], poi, resamples, seed + 1),
    }


def pair_scores(
    tasks: dict[str, Any], pair: str, metric: str, reference: str
) -> dict[str, dict[str, np.ndarray] | None]:
    """task -> arm -> normalised per-run scores of both arms of ``pair`` (normalised by
    ``reference``'s mean); None for a task where the pair is unfinished or the score undefined."""
    out: dict[str, dict[str, np.ndarray] | None] = {}
    for task, t in tasks.items():
        c = t["pairs"].get(pair, {})
        if "verdicts" not in c:
            out[task] = None
            continue
        arms = t["arms"]
        ref = arms[reference][metric]["per_seed"]
        found = {arm: normalised(arms[arm][metric]["per_seed"], ref) for arm in pair.split(" vs ")}
        out[task] = None if any(s is None for s in found.values()) else found  # type: ignore[misc]
    return out


def summarise_aggregates(exp: Experiment, summary: dict[str, Any]) -> dict[str, Any]:
    """pair -> metric -> {"better", "tasks": task -> aggregate or None, "across": aggregate
    over every task or None}."""
    out: dict[str, Any] = {}
    metrics = aggregated_metrics(exp)
    for k, (a, b) in enumerate(exp.pairs):
        pair = f"{a} vs {b}"
        by_metric = {}
        for j, (metric, better) in enumerate(metrics.items()):
            scores = pair_scores(summary["tasks"], pair, metric, b)
            seed = AGGREGATE_SEED + 100 * k + 10 * j
            per_task = {
                task: None if s is None else aggregate([s[a]], [s[b]], better, exp.resamples, seed)
                for task, s in scores.items()
            }
            known = [s for s in scores.values() if s is not None]
            across = None
            if len(known) == len(scores) and len(scores) > 1:
                across = aggregate(
                    [s[a] for s in known], [s[b] for s in known], better, exp.resamples, seed + 5
                )
            by_metric[metric] = {"better": better, "tasks": per_task, "across": across}
        out[pair] = by_metric
    return out


def profile_scores(exp: Experiment, summary: dict[str, Any], metric: str) -> dict[str, list]:
    """arm -> one array of normalised scores per task, every arm of the pairs normalised by the
    first pair's arm b; {} unless every task has every pair finished with a defined score."""
    reference = exp.pairs[0][1]
    arms = list(dict.fromkeys(arm for pair in exp.pairs for arm in pair))
    out: dict[str, list] = {arm: [] for arm in arms}
    for t in summary["tasks"].values():
        if any("verdicts" not in t["pairs"].get(f"{a} vs {b}", {}) for a, b in exp.pairs):
            return {}
        ref = t["arms"][reference][metric]["per_seed"]
        for arm in arms:
            s = normalised(t["arms"][arm][metric]["per_seed"], ref)
            if s is None:
                return {}
            out[arm].append(s)
    return out


def has_profiles(exp: Experiment, summary: dict[str, Any]) -> bool:
    """Whether some aggregated metric has performance profiles (every pair finished)."""
    return any(profile_scores(exp, summary, m) for m in aggregated_metrics(exp))


def save_profiles(exp: Experiment, summary: dict[str, Any], path: Any, label: Any = str) -> bool:
    """The performance profiles of every aggregated metric (one panel each) with 95%
    stratified bootstrap bands: the share of runs whose score exceeds each threshold, or, for a
    metric where lower is better, lies at or below it, so that a higher curve is better in
    every panel; False (nothing written) where no metric has them yet."""
    from safeoc.plotting.experiments import save_performance_profiles

    panels = {}
    for j, (metric, better) in enumerate(aggregated_metrics(exp).items()):
        scores = profile_scores(exp, summary, metric)
        if not scores:
            continue
        pooled = np.concatenate([np.concatenate(s) for s in scores.values()])
        taus = np.linspace(pooled.min(), pooled.max(), PROFILE_POINTS)
        curves = {}
        for k, (arm, s) in enumerate(scores.items()):
            low, high = profile_band(s, taus, exp.resamples, AGGREGATE_SEED + 10 * j + k)
            profile = performance_profile(s, taus)
            if better == "lower":  # the share at or below each threshold: higher is better
                profile, low, high = 1 - profile, 1 - high, 1 - low
            curves[arm] = (profile, low, high)
        panels[metric] = (better, taus, curves)
    if not panels:
        return False
    save_performance_profiles(path, panels, exp.pairs[0][1], label)
    return True


def cell(found: dict[str, Any] | None, key: str) -> str:
    if found is None:
        return "n/a"
    low, high = found[key + "_ci95"]
    return f"{found[key]:.2f} [{low:.2f}, {high:.2f}]"


def aggregate_lines(
    exp: Experiment, aggregates: dict[str, Any], label: Any, figure: bool
) -> list[str]:
    """The report's section: per pair a table, a row per aggregated metric and task (and over
    every task), of the IQM and the probability of improvement; then the profiles' figure."""
    if not aggregates or not any(aggregates.values()):
        return []
    several = len(exp.tasks) > 1
    lines = [
        "## The field's aggregate measures",
        "",
        "Descriptive, beside the claims (no verdict rests on them; Agarwal et al., 2021, with "
        "rliable's definitions). Per pair a against b, each run's value of each metric a claim "
        "compares by its mean is normalised by b's mean on the same task, 1 + (x - m_b) / |m_b| "
        "(b's mean scores 1; a larger value, a larger score). IQM: the interquartile mean of a's "
        "scores" + (" on a task, and over every run of every task" if several else "") + "; "
        "P(a better): the probability that a run of a is better than a run of b (the "
        "Mann-Whitney U / nm, ties 1/2" + (", averaged over tasks" if several else "") + "), "
        "better meaning the claim's direction. 95% stratified bootstrap CIs "
        f"({exp.resamples:,} resamples, runs resampled within each task and arm).",
        "",
    ]
    for pair, by_metric in aggregates.items():
        a, b = pair.split(" vs ")
        lines += [
            f"**{pair}**",
            "",
            f"| metric (better) | task | IQM of {a} | P({a} better than {b}) |",
            "|---|---|---|---|",
        ]
        for metric, m in by_metric.items():
            rows = [*m["tasks"].items(), *([("all tasks", m["across"])] if several else [])]
            for task, found in rows:
                name = f"{label(metric)} ({m['better']})"
                lines.append(f"| {name} | {task} | {cell(found, 'iqm')} | {cell(found, 'poi')} |")
        lines.append("")
    if figure:
        lines += [
            f"![performance profiles]({PROFILE_FIGURE})",
            "",
            f"The performance profiles: the share of runs{' of every task' if several else ''} "
            f"whose score (normalised by {exp.pairs[0][1]}'s mean per task) exceeds each "
            "threshold, with 95% stratified bootstrap bands.",
            "",
        ]
    return lines
