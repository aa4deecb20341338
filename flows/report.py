"""`combou report`: the paper's Table 1 and Figures 3-4 from MLflow.

Reads the latest grid (parent run) of an experiment and its child runs: a Markdown table of
final/normalized_score (mean ± std over seeds, env × variant) with the paper's numbers beside ours,
and one PNG per env of eval/normalized_score against epoch per variant (smoothed, shaded ± std over
seeds). Both are written to COMBOU_HOME/reports/<name>/ and logged to the parent run.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Optional

import numpy as np

from combou_core.errors import CombouError
from combou_core.variants import VARIANTS
from pipeline.store import combou_home

from .tracking import Tracker, tracking_uri

# The paper's Table 1 (D4RL normalized score, mean ± std).
PAPER = {
    ("walker2d", "b1"): (82.4, 10.2), ("hopper", "b1"): (39.9, 16.7),
    ("walker2d", "b2"): (-0.2, 0.0), ("hopper", "b2"): (29.7, 10.0),
    ("walker2d", "v1"): (100.8, 9.9), ("hopper", "v1"): (55.4, 9.3),
    ("walker2d", "v2"): (108.5, 1.6), ("hopper", "v2"): (66.5, 16.0),
    ("walker2d", "v3"): (106.1, 5.4), ("hopper", "v3"): (95.2, 8.4),
}


def _fmt(vals: list[float]) -> str:
    if not vals:
        return "—"
    return f"{np.mean(vals):.1f} ± {np.std(vals):.1f} (n={len(vals)})"


def smooth(y: np.ndarray, weight: float = 0.6) -> np.ndarray:
    """TensorBoard-style exponential moving average (the paper's curves are smoothed this way)."""
    out, last = np.empty_like(y, dtype=float), None
    for i, v in enumerate(y):
        last = v if last is None else weight * last + (1 - weight) * v
        out[i] = last
    return out


def collect(name: str, parent_run_id: Optional[str] = None):
    """The grid's latest parent run and, per (env, variant, seed), the newest finished child run in the
    experiment (a later `stage --downstream` or a rerun of one variant replaces only its own rows)."""
    if not Path(tracking_uri().removeprefix("sqlite:///")).exists() and tracking_uri().startswith("sqlite:"):
        raise CombouError(f"no MLflow store at {tracking_uri()}: run `combou grid --name {name}` first")
    tr = Tracker(name, create=False)
    c = tr.client
    if parent_run_id is None:
        parents = c.search_runs([tr.experiment_id], "tags.`combou.role` = 'grid'", max_results=1,
                                order_by=["attributes.start_time DESC"])
        if not parents:
            raise CombouError(f"no grid in MLflow experiment {name!r} (store {tr.uri}): run `combou grid --name {name}` first")
        parent_run_id = parents[0].info.run_id
        filt = "tags.`combou.role` = 'run' and attributes.status = 'FINISHED'"
    else:
        filt = f"tags.`mlflow.parentRunId` = '{parent_run_id}'"
    runs = c.search_runs([tr.experiment_id], filt, max_results=5000, order_by=["attributes.start_time DESC"])
    latest: dict = {}
    for r in runs:
        ident = (r.data.tags.get("env"), r.data.tags.get("variant"), r.data.tags.get("seed"))
        latest.setdefault(ident, r)
    return tr, parent_run_id, list(latest.values())


def write_report(name: str = "combou", out_dir: Optional[str] = None, parent_run_id: Optional[str] = None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr, parent, children = collect(name, parent_run_id)
    out = Path(out_dir) if out_dir else combou_home() / "reports" / name
    out.mkdir(parents=True, exist_ok=True)
    finals: dict[tuple[str, str], list[float]] = defaultdict(list)
    curves: dict[tuple[str, str], list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)
    for r in children:
        env, variant = r.data.tags.get("env"), r.data.tags.get("variant")
        if not env or not variant:
            continue
        if "final/normalized_score" in r.data.metrics:
            finals[(env, variant)].append(r.data.metrics["final/normalized_score"])
        hist = tr.client.get_metric_history(r.info.run_id, "eval/normalized_score")
        if hist:
            hist = sorted(hist, key=lambda m: m.step)
            curves[(env, variant)].append((np.array([m.step for m in hist]), np.array([m.value for m in hist])))
    envs = sorted({e for e, _ in finals} | {e for e, _ in curves})
    if not envs:
        raise CombouError(f"grid {parent} in {name!r} has no finished runs to report")
    variants = [v for v in VARIANTS if any((e, v) in finals for e in envs)]
    lines = [f"# COMBOU report: {name}", "",
             f"final/normalized_score (mean ± std over seeds), experiment `{name}`, newest finished run per "
             f"(env, variant, seed); logged to grid run `{parent}`; "
             "paper = the paper's Table 1.", "",
             "| method | " + " | ".join(f"{e} (ours) | {e} (paper)" for e in envs) + " |",
             "|---|" + "---|---|" * len(envs)]
    for v in variants:
        cells = []
        for e in envs:
            p = PAPER.get((e, v))
            cells += [_fmt(finals.get((e, v), [])), f"{p[0]:.1f} ± {p[1]:.1f}" if p else "—"]
        lines.append(f"| {v.upper()} {VARIANTS[v].description} | " + " | ".join(cells) + " |")
    md_path = out / "report.md"
    pngs = []
    for e in envs:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for v in VARIANTS:
            runs = curves.get((e, v))
            if not runs:
                continue
            n = min(len(x) for x, _ in runs)
            steps = runs[0][0][:n]
            ys = np.stack([smooth(y[:n]) for _, y in runs])
            mean, std = ys.mean(0), ys.std(0)
            ax.plot(steps, mean, label=f"{v.upper()} {VARIANTS[v].description}")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        ax.set_xlabel("epoch")
        ax.set_ylabel("normalized score")
        ax.set_title(f"{e}: evaluation during training (smoothed, ± std over seeds)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        png = out / f"curves_{e}.png"
        fig.savefig(png, dpi=110)
        plt.close(fig)
        pngs.append(png)
        lines += ["", f"![{e}]({png.name})"]
    md_path.write_text("\n".join(lines) + "\n")
    tr.log_artifact(parent, md_path, "report")
    for p in pngs:
        tr.log_artifact(parent, p, "report")
    return "\n".join(lines), pngs
