"""``report.md`` of the four-rooms reproduction, rendered from its ``summary.json``."""

from __future__ import annotations

from typing import Any

SUMMARY_KEYS = """\
| key | meaning |
|---|---|
| `settings` | the reproduction's settings (trials, episodes, psi, seed, sweep, evaluation sizes, `final_window`) |
| `algorithm_configs` | the full learner configuration of each algorithm |
| `temperature` | `chosen`, whether it was `chosen_by_sweep`, the `rule`, and the `sweep` rows |
| `algorithms.<name>.<metric>` | `mean`, `ci95` (95% percentile bootstrap over trials) and `n` of a per-trial metric |
| `algorithms.<name>.return_std_across_trials` | sample std (ddof 1) across trials of the final return, with `ci95` |
| `final_episode_length` | mean episode length over the final window |
| `claims.<claim>` | `ratio_safe_over_oc`, its `ratio_ci95`, a p-value and `reproduced` |
| `wall_time_s` | seconds per stage |

Per-trial metrics: `final_return` and `final_discounted_return` (mean over the final window of
episodes), `frozen_share` (share of steps in frozen cells over that window),
`mean_return_exact` (exact mean of the discounted return, averaged over start states),
`variance_exact` and `variance_mc` (variance of the discounted return averaged over the 103
start states, exact and Monte Carlo, for the first `eval_policies` trials) and
`variance_exact_all` (exact, all trials).
"""

METRIC_LABELS = (
    ("final_return", "final return (undiscounted)"),
    ("final_discounted_return", "final discounted return"),
    ("frozen_share", "share of steps in frozen cells"),
    ("mean_return_exact", "exact mean of the discounted return (over starts)"),
    ("variance_mc", "variance of return over starts, Monte Carlo"),
    ("variance_exact", "variance of return over starts, exact (same policies)"),
    ("variance_exact_all", "variance of return over starts, exact (all trials)"),
)


def fmt(x: float, digits: int = 3) -> str:
    return f"{x:.{digits}g}" if abs(x) < 1e4 else f"{x:.0f}"


def interval(ci: list[float]) -> str:
    return f"[{fmt(ci[0])}, {fmt(ci[1])}]"


def render_report(summary: dict[str, Any]) -> str:
    """The whole report as Markdown."""
    s = summary["settings"]
    oc_cfg = summary["algorithm_configs"]["option-critic"]
    temp = summary["temperature"]
    lines = [
        "# Four rooms: option-critic against Safe OC",
        "",
        'A reproduction of the four-rooms experiment of "Learning Options using Constrained '
        'Return Variance" (Figures 1-4), made by',
        "",
        "```",
        f"safeoc reproduce fourrooms --trials {s['trials']} --episodes {s['episodes']} "
        f"--psi {s['psi']} --seed {s['seed']}" + (" --quick" if s["trials"] < 10 else ""),
        "```",
        "",
        f"with safeoc {summary['safeoc_version']}. Every number below comes from that run "
        "(`summary.json` holds them all).",
        "",
        "## Settings",
        "",
        "| setting | value | source |",
        "|---|---|---|",
        f"| environment | `{summary['env']}`, frozen reward N(0, std 8), slip 1/3, 500-step "
        "limit | paper / docs/environment.md |",
        f"| trials per algorithm | {s['trials']} | paper (Fig. 2: 50) |",
        f"| episodes per trial | {s['episodes']} | not in the paper |",
        f"| psi (Safe OC) | {s['psi']} (option-critic: 0) | paper |",
        f"| gamma | {oc_cfg['gamma']} | paper |",
        f"| step sizes Q, sigma, theta, nu, kappa | {oc_cfg['alpha_q']}, {oc_cfg['alpha_sigma']}, "
        f"{oc_cfg['alpha_theta']}, {oc_cfg['alpha_nu']}, {oc_cfg['alpha_kappa']} | paper |",
        f"| options | {oc_cfg['n_options']} | paper (Fig. 3: 4) |",
        f"| option bootstrap | {oc_cfg['bootstrap']} | paper's Algorithm 1 (max/min) |",
        f"| temperature T | {temp['chosen']} | "
        + ("chosen by the sweep below |" if temp["chosen_by_sweep"] else "given |"),
        f"| policies evaluated (Fig. 4) | {s['eval_policies']} x {s['rollouts']} roll-outs "
        "from each of the 103 start states | paper (25 x 100) |",
        f"| final window | last {s['final_window']} episodes | our choice |",
        f"| seed | {s['seed']} | |",
        "",
        "The variance is that of the discounted return (gamma 0.99) from each start state with "
        "the first option drawn from mu; Monte Carlo roll-outs stop at the 500-step limit, the "
        "exact evaluator is infinite-horizon (the difference is below 0.99^500 = 0.7% of the "
        "value scale).",
        "",
        "## How the temperature was chosen",
        "",
    ]
    if temp["chosen_by_sweep"]:
        lines += [
            f"The paper gives no temperature. Both algorithms were trained at each "
            f"T in {s['sweep_temperatures']} ({s['sweep_trials']} trials x "
            f"{s['sweep_episodes']} episodes, seed {s['seed'] + 1}, not the seed of the main "
            f"run); the rule: {temp['rule']}. Chosen: **T = {temp['chosen']}**.",
            "",
            "| T | algorithm | final discounted return | final return | std across trials "
            "| frozen share |",
            "|---|---|---|---|---|---|",
        ]
        for r in temp["sweep"]:
            lines.append(
                f"| {r['temperature']} | {r['algorithm']} | {fmt(r['discounted_return'])}"
                f" | {fmt(r['return'])} | {fmt(r['return_std_across_trials'])} | "
                f"{fmt(r['frozen_share'])} |"
            )
    else:
        lines.append(f"The temperature was given: T = {temp['chosen']} (no sweep).")
    lines += [
        "",
        "## Figures",
        "",
        "![Fig. 1](fig1_environment.png)",
        "",
        "Fig. 1: the frozen four rooms; F is the frozen patch, G the goal.",
        "",
        "![Fig. 2a](fig2_return.png)",
        "",
        "![Fig. 2b](fig2_td_error.png)",
        "",
        f"Fig. 2: return and sum of |TD error| per episode, mean +- sample std (ddof 1) over "
        f"{s['trials']} trials (each trial smoothed by a moving average of 20 episodes). Every "
        "std across trials in this report is the sample std (ddof 1).",
        "",
        "![Fig. 3](fig3_trajectories.png)",
        "",
        f"Fig. 3: {s['trajectories']} test-time trajectories of trial 0's final policies from "
        f"cell {tuple(s['trajectory_start'])}, one panel each (rows: algorithms); the colour is "
        "the option in control, the black dot the start; each panel's title says whether and "
        "after how many steps the trajectory reached G.",
        "",
        "![Fig. 4](fig4_variance.png)",
        "",
        f"Fig. 4: variance of return per start state, averaged over {s['eval_policies']} "
        f"policies; top: Monte Carlo ({s['rollouts']} roll-outs per start state), bottom: "
        "exact; one colour scale per algorithm (its colour bar below its column), so that each "
        "algorithm's structure shows. On one scale for all four panels "
        "([fig4_variance_shared_scale.png](fig4_variance_shared_scale.png)) the panels of the "
        "algorithm with the smaller variance look nearly white (the exact mean variance of Safe "
        f"OC is {summary['claims']['lower_variance_exact']['ratio_safe_over_oc']:.2g} of "
        "option-critic's).",
        "",
        "## Results",
        "",
        "Means over trials with 95% bootstrap intervals.",
        "",
        "| metric | option-critic | Safe OC |",
        "|---|---|---|",
    ]
    algs = summary["algorithms"]
    for key, label in METRIC_LABELS:
        cells = [
            f"{fmt(algs[a][key]['mean'])} {interval(algs[a][key]['ci95'])}"
            for a in ("option-critic", "Safe OC")
        ]
        lines.append(f"| {label} | {cells[0]} | {cells[1]} |")
    cells = [
        f"{fmt(algs[a]['return_std_across_trials']['value'])} "
        f"{interval(algs[a]['return_std_across_trials']['ci95'])}"
        for a in ("option-critic", "Safe OC")
    ]
    lines.append(f"| std of the final return across trials | {cells[0]} | {cells[1]} |")
    lengths = summary["final_episode_length"]
    lines.append(
        f"| final episode length | {fmt(lengths['option-critic'])} | {fmt(lengths['Safe OC'])} |"
    )
    lines += [
        "",
        "## The paper's claims",
        "",
        "| claim | Safe OC / option-critic | 95% interval | p-value | reproduced |",
        "|---|---|---|---|---|",
    ]
    for c in summary["claims"].values():
        p = c.get("mann_whitney_p_one_sided", c.get("levene_p_two_sided"))
        test = "Mann-Whitney, one-sided" if "mann_whitney_p_one_sided" in c else "Levene"
        lines.append(
            f"| {c['claim']} | {fmt(c['ratio_safe_over_oc'])} | "
            f"{interval(c['ratio_ci95'])} | {p:.2g} ({test}) | "
            f"{'yes' if c['reproduced'] else '**no**'} |"
        )
    verdicts = [c["reproduced"] for c in summary["claims"].values()]
    lines += [
        "",
        (
            "All claims reproduce with these settings."
            if all(verdicts)
            else "Not every claim reproduces with these settings; the table says which."
        ),
        "",
        "A claim counts as reproduced when its test rejects at the 5% level in the paper's "
        "direction and the bootstrap interval of the ratio lies below 1 (for the frozen share: "
        "the test alone).",
        "",
        "Why option-critic spends so long in the frozen patch: with the greedy bootstrap, "
        "max over options of value estimates that carry the frozen reward noise is biased "
        "upward there, so the patch looks better than it is (the bias grows as T falls; see the "
        "sweep). psi sigma penalises exactly those noisy estimates.",
        "",
        "What the exact evaluator adds (docs/theory.md): the learned sigma of Algorithm 1 is "
        "not the variance of return, the paper's update is not the gradient of its objective "
        "for psi > 0, and with the on-policy option bootstrap (or the true gradient) Safe OC "
        "settles where it seldom reaches the goal; the greedy max/min bootstrap of Algorithm 1 "
        "is what carries it to the goal while avoiding the frozen patch.",
        "",
        "## Wall time",
        "",
        "| stage | seconds |",
        "|---|---|",
    ]
    for stage, seconds in summary["wall_time_s"].items():
        lines.append(f"| {stage} | {seconds:.1f} |")
    lines += [
        f"| total | {sum(summary['wall_time_s'].values()):.1f} |",
        "",
        "## Keys of summary.json",
        "",
        SUMMARY_KEYS,
    ]
    return "\n".join(lines)
