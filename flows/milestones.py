"""A report's runs read at budgets they have reached (`combou report --at-epochs 100 300 1000`).

A run's score at milestone E is computed from its evaluations up to epoch E exactly as the run's own
final and best are at its end: final = the mean of the last `run.final_window` evaluations up to E,
best = the best evaluation up to E. A run that has not reached E yet has no cell there (its latest
epoch is named instead), so a table of a study in progress never mixes budgets. The budget curve
plots the final score against gradient steps, one line per variant (the mean over the seeds that got
there), each seed's value marked, and the paper's 1M-step score as a star.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from combou_core.evaluation import final_and_best
from combou_core.variants import VARIANTS

from .sweep_report import variant_order

STEPS_PER_EPOCH = 1000  # every profile's; the curve's x axis is gradient steps


def at_epoch(rec, epoch: int) -> Optional[tuple[float, float]]:
    """(final, best) of `rec` at `epoch`, or None where the run has not reached it."""
    if rec.summary or not len(rec.epochs) or int(rec.epochs.max()) < epoch:
        return None
    keep = rec.epochs[: rec.keep] <= epoch
    return final_and_best(rec.scores[: rec.keep][keep], rec.final_window)


def _mean_std(vals: list[float]) -> str:
    if not vals:
        return "—"
    return f"{np.mean(vals):.1f}" + (f" ± {np.std(vals):.1f}" if len(vals) > 1 else "")


def milestones_markdown(recs: Sequence, epochs: Sequence[int], paper: dict) -> str:
    """Per milestone and env: every seed's final / best, the mean over the seeds there, the paper's."""
    lines = ["## At each budget", "",
             "Each cell: final / best at that epoch (final: the mean of the run's last `run.final_window` "
             "evaluations up to it). A run short of the epoch shows where it is instead. The paper's "
             "column is its 1M-step score.", ""]
    seeds = sorted({r.seed for r in recs})
    for epoch in epochs:
        for env in sorted({r.env for r in recs}):
            rs = [r for r in recs if r.env == env]
            lines += [f"### {env} at epoch {epoch} ({epoch * STEPS_PER_EPOCH // 1000}k gradient steps)", "",
                      "| variant | " + " | ".join(f"seed {s}" for s in seeds) + " | final, mean ± std | paper (1M) |",
                      "|---|" + "---|" * (len(seeds) + 2)]
            for v in sorted({r.variant for r in rs}, key=variant_order):
                cells, finals = [], []
                for s in seeds:
                    run = next((r for r in rs if r.variant == v and r.seed == s), None)
                    if run is None:
                        cells.append("")
                        continue
                    got = at_epoch(run, epoch)
                    if got is None:
                        last = int(run.epochs.max()) if len(run.epochs) else 0
                        cells.append(f"(at epoch {last})" + (" ✗" if run.diverged else ""))
                    else:
                        finals.append(got[0])
                        cells.append(f"{got[0]:.1f} / {got[1]:.1f}")
                p = paper.get((env, v))
                pcell = "" if p is None else f"{p[0]:.1f}" + (f" ± {p[1]:.1f}" if p[1] is not None else "")
                lines.append(f"| {v} | " + " | ".join(cells) + f" | {_mean_std(finals)} | {pcell} |")
            lines.append("")
    return "\n".join(lines)


def running_final(rec) -> tuple[np.ndarray, np.ndarray]:
    """(epochs, the final score at each evaluated epoch): the curve a run's final traces as it trains."""
    e, s = rec.epochs[: rec.keep], rec.scores[: rec.keep]
    vals = [float(np.mean(s[max(0, i + 1 - rec.final_window): i + 1])) for i in range(len(s))]
    return np.asarray(e), np.asarray(vals)


def budget_curve(recs: Sequence, env: str, epochs: Sequence[int], paper: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    rs = [r for r in recs if r.env == env and not r.summary and len(r.epochs)]
    for v in sorted({r.variant for r in rs}, key=variant_order):
        runs = [r for r in rs if r.variant == v]
        curves = [running_final(r) for r in runs]
        n = min(len(x) for x, _ in curves)
        line, = ax.plot(curves[0][0][:n] * STEPS_PER_EPOCH, np.mean([y[:n] for _, y in curves], 0),
                        label=f"{v.upper()} {VARIANTS[v].description if v in VARIANTS else ''} (seeds: {len(runs)})")
        for r in runs:
            for m in epochs:
                got = at_epoch(r, m)
                if got is not None:
                    ax.plot(m * STEPS_PER_EPOCH, got[0], "x", color=line.get_color(), ms=7)
        if (env, v) in paper:
            ax.plot(1_000_000, paper[(env, v)][0], "*", color=line.get_color(), ms=12)
    ax.set_xscale("log")
    ax.set_xlabel("gradient steps")
    ax.set_ylabel("final normalized score (mean of the last evaluations)")
    ax.set_title(f"{env}: final score against the budget (x: each seed at a milestone; ★: the paper at 1M)",
                 fontsize=9)
    for m in epochs:
        ax.axvline(m * STEPS_PER_EPOCH, color="k", lw=0.5, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_milestones(recs: Sequence, epochs: Sequence[int], paper: dict, out: Path) -> tuple[str, list[Path]]:
    md = milestones_markdown(recs, epochs, paper)
    (out / "milestones.md").write_text(md + "\n")
    pngs = []
    for env in sorted({r.env for r in recs if not r.summary and len(r.epochs)}):
        png = out / f"budget_{env}.png"
        budget_curve(recs, env, epochs, paper, png)
        pngs.append(png)
    return md, pngs
