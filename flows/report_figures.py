"""A report's figures per env: the evaluation curves and the Q check (`combou report`, flows/report.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from combou_core.variants import VARIANTS

from .records import RunRecord, smooth, unit_of
from .sweep_report import variant_order


def plot_env(recs: list[RunRecord], env: str, kind: str, path: Path, point_order: tuple[str, ...] = ("",)) -> None:
    """kind "curves": the smoothed evaluation curve (cut where the collapse rule cut it); kind "q":
    q/push_up against L's discounted return. In a sweep grid, one line per variant and sweep point
    (points in `point_order`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(7, 4.5))
    # one line per variant, or per variant and sweep point in a sweep grid
    rank = {p: i for i, p in enumerate(point_order)}
    tops: list[float] = []  # the highest point of each finished run's line
    spread_shown = False  # a band over more than one seed
    groups = sorted({(r.variant, r.point) for r in recs if r.env == env and r.variant in VARIANTS},
                    key=lambda g: (variant_order(g[0]), rank.get(g[1], len(rank)), g[1]))
    for v, point in groups:
        rs = [r for r in recs if r.env == env and r.variant == v and r.point == point]
        what = f"{v.upper()} {VARIANTS[v].description}" + (f", {point}" if point else "")

        def curve(r):
            return (r.epochs[: r.keep], smooth(r.scores[: r.keep])) if kind == "curves" else r.push_up

        series = [curve(r) for r in rs if not r.diverged]
        series = [(x, y) for x, y in series if len(x)]
        color = None
        tops += [float(np.max(y)) for _, y in series]
        if series:
            n = min(len(x) for x, _ in series)
            ys = np.stack([y[:n] for _, y in series])
            mean, std = ys.mean(0), ys.std(0)
            line, = ax.plot(series[0][0][:n], mean, label=f"{what} (n={len(series)})")
            if len(series) > 1:
                ax.fill_between(series[0][0][:n], mean - std, mean + std, alpha=0.2)
                spread_shown = True
            color = line.get_color()
        for r in rs:  # a diverged run on its own, to where it stopped
            x, y = curve(r)
            if r.diverged and len(x):
                line, = ax.plot(x, y, ls="--", lw=1, color=color, label=f"{what}, s{r.seed} ({r.diverged_at})")
                color = line.get_color()
    if kind == "q" and tops:  # a diverged run's Q (up to max_abs_q) would flatten every other line
        ref = next((r.ref_return for r in recs if r.env == env and r.ref_return is not None), 0.0)
        ax.set_ylim(top=1.5 * max(max(tops), ref))
    spread = ", ± std over seeds" if spread_shown else ""
    if kind == "curves":
        ax.set_ylabel(unit_of(recs, env))
        ax.set_title(f"{env}: evaluation during training (smoothed{spread})")
    else:
        ref = next((r.ref_return for r in recs if r.env == env and r.ref_return is not None), None)
        if ref is not None:
            ax.axhline(ref, color="k", ls="--", lw=1, label="ref/data_return (L's discounted MC return)")
        ax.set_ylabel("q/push_up")
        ax.set_title(f"{env}: Q at the push-up pairs" + (f" ({spread[2:]})" if spread else ""))
    ax.set_xlabel("epoch")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # epochs are whole numbers
    if ax.get_legend_handles_labels()[0]:  # runs without Q history (BC, an old report's) draw none
        ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
