"""The report's sweep part: for a grid with sweep axes, the final score against each swept value.

Runs carry their sweep point as `sweep.<key>` tags (the values as `pipeline.sweep.format_value` writes
them); each grid's parent run holds its definition (param `sweep`), which fixes the order of the axes
and of their values: the reported grid's first, then the experiment's earlier launches' (a sweep whose
remaining points were launched later keeps the order of its first, full launch). Per env this writes
`sweep_<env>_<axis>.png` (one line per variant, or per variant and value of the other axes, mean ± std
over seeds and each seed's final), `sweep_<env>.csv` (the plotted numbers) and a markdown table of
every point's final score by variant.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from combou_core.errors import CombouError
from combou_core.variants import VARIANTS
from pipeline.sweep import format_value, parse_tag_value

from .records import mean_std, point_label, unit_of

Axes = list[tuple[str, list[str]]]
"""(key, values as tagged) per axis, in the sweep's order."""

CSV_FIELDS = ("env", "point", "variant", "seeds", "final_mean", "final_std", "best_mean", "best_std")


def variant_order(v: str) -> int:
    """The variant table's order (paper variants, then baselines); unknown names last."""
    return list(VARIANTS).index(v) if v in VARIANTS else 99


def numeric(values: list[str]) -> Optional[list[float]]:
    """The values as numbers if every one is a number (not a bool), else None (a categorical axis)."""
    parsed = [parse_tag_value(v) for v in values]
    if all(isinstance(p, (int, float)) and not isinstance(p, bool) for p in parsed):
        return [float(p) for p in parsed]
    return None


def merged_order(orders: list[list[str]]) -> list[str]:
    """One order of every value of `orders`: the first list's, then each later list's values it lacks,
    each placed before the value that follows it there (at the end if none does)."""
    out = list(orders[0]) if orders else []
    for order in orders[1:]:
        for i, v in enumerate(order):
            if v in out:
                continue
            after = next((w for w in order[i + 1:] if w in out), None)
            out.insert(out.index(after) if after is not None else len(out), v)
    return out


def axes_of(recs, definitions: Sequence[Optional[str]]) -> Axes:
    """The swept keys and their values, in the order of `definitions` (sweep definitions as the grids'
    parents hold them, the reported grid's first; None for a grid without a sweep) merged as
    `merged_order` does, then keys and values only runs of no definition have (included ones), by name.
    An axis of numbers is ascending."""
    defined = [json.loads(d) for d in definitions if d]
    keys = [k for k in merged_order([list(d) for d in defined]) if any(k in r.sweep for r in recs)]
    keys += sorted({k for r in recs for k in r.sweep} - set(keys))
    out = []
    for k in keys:
        seen = {r.sweep[k] for r in recs if k in r.sweep}
        order = [v for v in merged_order([[format_value(x) for x in d.get(k, [])] for d in defined]) if v in seen]
        values = order + sorted(seen - set(order))
        num = numeric(values)
        out.append((k, [v for _, v in sorted(zip(num, values))] if num is not None else values))
    return out


def check_point(point: dict, definition: Optional[str], name: str) -> None:
    """An `--include-at` point names the grid's swept keys, so that its runs sit on the grid's axes."""
    if definition is None:
        return
    keys = sorted(json.loads(definition))
    if sorted(point) != keys:
        raise CombouError(f"--include-at {point_label(point)}: grid {name!r} sweeps {', '.join(keys)}; "
                          "give a value for each of them")


def points(recs, axes: Axes) -> list[str]:
    """The sweep points the runs hold ('data.n_labeled=1000, ...'), in the sweep's order."""
    rank = {k: {v: i for i, v in enumerate(vals)} for k, vals in axes}
    present = {r.point: r.sweep for r in recs}
    return sorted(present, key=lambda p: [rank[k].get(present[p].get(k), -1) for k, _ in axes])


def _stats(rs) -> tuple[float, float, float, float]:
    fin, best = [r.final for r in rs], [r.best for r in rs]
    return float(np.mean(fin)), float(np.std(fin)), float(np.mean(best)), float(np.std(best))


def overview_markdown(recs, axes: Axes) -> str:
    """Per env: every sweep point's final score by variant (mean ± std over seeds, seeds in brackets;
    one seed's value alone)."""
    variants = sorted({r.variant for r in recs}, key=variant_order)
    described = "; ".join(f"`{k}` = " + ", ".join(v) for k, v in axes)
    lines = ["## Sweep: final score at every point", "",
             f"Axes: {described}. Final score (normalized; the episode return on an env without D4RL reference "
             "returns), mean ± std over seeds (seeds in brackets).", ""]
    for e in sorted({r.env for r in recs}):
        lines += [f"### {e}", "", "| point | " + " | ".join(v.upper() for v in variants) + " |",
                  "|---|" + "---|" * len(variants)]
        for p in points([r for r in recs if r.env == e], axes):
            cells = []
            for v in variants:
                rs = [r for r in recs if r.env == e and r.point == p and r.variant == v]
                cells.append(f"{mean_std([r.final for r in rs])} ({len(rs)})" if rs else "—")
            lines.append(f"| {p or '(no sweep)'} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def sweep_figure(recs, env: str, key: str, axes: Axes):
    """The figure of final score against `key`'s values on `env`: one line per variant (and per value
    of the other axes), mean ± std over seeds as a band, and each seed's final as a cross. The caller
    saves and closes it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    values = dict(axes)[key]
    others = [k for k, _ in axes if k != key]
    num = numeric(values)
    x_of = {v: (num[i] if num is not None else float(i)) for i, v in enumerate(values)}
    fig, ax = plt.subplots(figsize=(7, 4.5))
    mine = [r for r in recs if r.env == env and key in r.sweep]
    for variant in sorted({r.variant for r in mine}, key=variant_order):
        rv = [r for r in mine if r.variant == variant]
        for rest in sorted({tuple(r.sweep.get(k, "") for k in others) for r in rv}):
            xs, means, stds, ns, seed_x, seed_y = [], [], [], [], [], []
            for v in values:
                rs = [r for r in rv if r.sweep[key] == v and tuple(r.sweep.get(k, "") for k in others) == rest]
                if rs:
                    m, s, _, _ = _stats(rs)
                    xs.append(x_of[v]), means.append(m), stds.append(s), ns.append(len(rs))
                    seed_x += [x_of[v]] * len(rs)
                    seed_y += [r.final for r in rs]
            if not xs:
                continue
            desc = VARIANTS[variant].description if variant in VARIANTS else ""
            label = f"{variant.upper()} {desc}".strip() + "".join(f", {k.rsplit('.', 1)[-1]}={x}" for k, x in zip(others, rest))
            m, s = np.array(means), np.array(stds)
            (line,) = ax.plot(xs, m, marker="o", label=f"{label} (n={min(ns)}-{max(ns)})" if min(ns) != max(ns) else f"{label} (n={ns[0]})")
            ax.fill_between(xs, m - s, m + s, alpha=0.2, color=line.get_color())
            # every seed's own final too: with two or three seeds a band alone hides how they differ
            ax.scatter(seed_x, seed_y, marker="x", s=24, color=line.get_color(), zorder=3)
    if num is not None and min(num) > 0 and max(num) / min(num) >= 10:
        ax.set_xscale("log")
    if num is None:
        ax.set_xticks(range(len(values)), values)
    elif len(values) <= 8:  # label the swept values themselves, not a log axis's decades
        ax.set_xticks(num, values)
        ax.minorticks_off()
    ax.set_xlabel(key)
    ax.set_ylabel(f"final {unit_of(mine, env)}")
    ax.set_title(f"{env}: final score against {key}\nline and band: mean ± std over seeds; ×: each seed", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def write_sweep(recs, axes: Axes, out: Path) -> tuple[str, list[Path]]:
    """The overview markdown, and per env the CSV and one figure per axis (paths returned)."""
    import matplotlib.pyplot as plt

    files = []
    for e in sorted({r.env for r in recs}):
        er = [r for r in recs if r.env == e]
        path = out / f"sweep_{e}.csv"
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=CSV_FIELDS + tuple(f"sweep.{k}" for k, _ in axes))
            w.writeheader()
            for p in points(er, axes):
                for v in sorted({r.variant for r in er}, key=variant_order):
                    rs = [r for r in er if r.point == p and r.variant == v]
                    if rs:
                        fm, fs, bm, bs = _stats(rs)
                        w.writerow({"env": e, "point": p, "variant": v, "seeds": len(rs), "final_mean": round(fm, 3),
                                    "final_std": round(fs, 3), "best_mean": round(bm, 3), "best_std": round(bs, 3),
                                    **{f"sweep.{k}": rs[0].sweep.get(k, "") for k, _ in axes}})
        files.append(path)
        for k, _ in axes:
            fig = sweep_figure(er, e, k, axes)
            png = out / f"sweep_{e}_{k}.png"
            fig.savefig(png, dpi=110)
            plt.close(fig)
            files.append(png)
    return overview_markdown(recs, axes), files
