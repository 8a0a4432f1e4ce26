"""The critic check's figure: every variance head against the Monte Carlo variance (log-log,
with the diagonal and the factor-2 band) and Q against the Monte Carlo mean (the data:
``experiments.critic_check``)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import NullFormatter

from safeoc.plotting import save_png


def _describe(s: dict[str, Any]) -> str:
    def num(x: Any, fmt: str) -> str:
        return "nan" if x is None or not math.isfinite(x) else format(x, fmt)

    share = s["within_factor_2"]
    within = "nan" if share is None or not math.isfinite(share) else f"{100 * share:.0f}%"
    verdict = "calibrated" if s.get("calibrated") else "not calibrated"
    return (
        f"median ratio {num(s['median_ratio'], '.3g')}, {within} within x2,\n"
        f"Spearman {num(s['spearman'], '.2f')}: {verdict}"
    )


def save_calibration_figure(
    path: Path,
    *,
    q: np.ndarray,
    mc_mean: np.ndarray,
    se_mean: np.ndarray,
    mc_var: np.ndarray,
    se_var: np.ndarray,
    estimates: dict[str, np.ndarray],
    summary: dict[str, Any],
    title: str,
) -> Path:
    """One log-log panel per variance head (estimate against MC variance, horizontal error
    bars of one standard error, those whose lower end lies below 0.1x cut there and counted in
    the panel's title, the diagonal, the band within a factor 2 and the constant baseline as a
    dotted line), then the Q panel (Q against the MC mean, linear axes)."""
    names = list(estimates)
    n = len(names) + 1
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.0 * rows), dpi=100, squeeze=False)
    flat = list(axes.ravel())
    x = np.asarray(mc_var, dtype=np.float64)
    err = np.asarray(se_var, dtype=np.float64)
    baseline = summary["constant_baseline"]
    for ax, name in zip(flat, names, strict=False):
        y = np.asarray(estimates[name], dtype=np.float64)
        ok = (x > 0) & (y > 0) & np.isfinite(x) & np.isfinite(y)
        cut = int((err[ok] > 0.9 * x[ok]).sum())  # a log axis cannot show x - se <= 0
        if ok.any():
            values = np.concatenate([x[ok], y[ok]])
            lo, hi = values.min() / 3.0, values.max() * 3.0
            widen = math.sqrt(max(1.0, 100.0 / (hi / lo)))  # at least two decades shown
            lo, hi = lo / widen, hi * widen
            line = np.geomspace(lo, hi, 50)
            ax.fill_between(line, line / 2, line * 2, color="tab:green", alpha=0.15, lw=0)
            ax.plot(line, line, color="black", lw=0.8)
            lower = np.minimum(err[ok], 0.9 * x[ok])
            ax.errorbar(x[ok], y[ok], xerr=[lower, err[ok]], fmt="o", ms=3, lw=0.6, color="tab:red")
            if baseline is not None and baseline > 0:
                ax.axhline(baseline, color="grey", ls=":", lw=1.0, label="constant baseline")
                ax.legend(frameon=False, fontsize=7, loc="upper left")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlim(lo, hi)
            ax.set_ylim(lo, hi)
            for axis in (ax.xaxis, ax.yaxis):
                axis.set_minor_formatter(NullFormatter())
        dropped = int((~ok).sum())
        note = f" ({dropped} states <= 0 not shown)" if dropped else ""
        if cut:
            note += f"\n({cut} lower error bars below 0.1x cut there)"
        ax.set_xlabel("Monte Carlo variance of G")
        ax.set_ylabel(f"sigma '{name}'")
        ax.set_title(f"'{name}'{note}\n{_describe(summary['variance'][name])}", fontsize=8)
    ax = flat[len(names)]
    mean, qv = np.asarray(mc_mean, dtype=np.float64), np.asarray(q, dtype=np.float64)
    span = np.concatenate([mean, qv])
    lo, hi = float(span.min()), float(span.max())
    pad = 0.1 * (hi - lo) if hi > lo else 1.0
    ax.plot([lo - pad, hi + pad], [lo - pad, hi + pad], color="black", lw=0.8)
    ax.errorbar(mean, qv, xerr=se_mean, fmt="o", ms=3, lw=0.6, color="tab:blue")
    ax.set_xlabel("Monte Carlo mean of G")
    ax.set_ylabel("Q(s, w)")
    ax.set_title(f"Q\n{_describe(summary['q'])}", fontsize=8)
    for extra in flat[n:]:
        extra.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return save_png(fig, path)
