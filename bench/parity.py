"""Learning parity of two grids that differ only in `run.matmul_precision`, each in its own COMBOU_HOME
(the precision is not in the keys of parts whose parity is shown, so one home would share them):

    for p in highest bf16; do
      COMBOU_HOME=/tmp/parity/$p OMP_NUM_THREADS=1 combou grid --envs hopper --variants b1 --seeds 0 1 2 \\
          --profile cpu --name parity-$p --set run.matmul_precision=$p --runner process --workers 1
    done
    .venv/bin/python bench/parity.py /tmp/parity/highest /tmp/parity/bf16

Per seed and precision, from the stores' manifests: final and best normalized score (evaluate stage),
COMBO's last-epoch q/data, alpha and entropy, and the dynamics and reward ensembles' elite holdout MSE;
then each precision's mean ± std over seeds, and whether the second's mean lies within the first's
seed range (min to max). The last line printed is one JSON object.
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

FIELDS = {  # column -> (stage, metric)
    "final": ("evaluate", "final/normalized_score"),
    "best": ("evaluate", "best/normalized_score"),
    "q/data": ("train_combo", "q/data"),
    "alpha": ("train_combo", "alpha"),
    "entropy": ("train_combo", "entropy"),
    "P holdout": ("train_dynamics", "dynamics/elite_holdout_mse"),
    "R holdout": ("train_reward", "reward/elite_holdout_mse"),
}


def read(home: Path) -> dict[int, dict]:
    """seed -> {column: value, "precision": {stage: ...}} from the store's manifests."""
    runs: dict[int, dict] = {}
    for m in sorted((home / "artifacts").glob("*/*/manifest.json")):
        man = json.loads(m.read_text())
        seed = man.get("config", {}).get("seed")
        if man["stage"] == "evaluate":
            seed = man["config"]["seed"] - 1_000_000
        if seed is None or man["stage"] not in {s for s, _ in FIELDS.values()}:
            continue
        rec = runs.setdefault(int(seed), {"precision": {}})
        rec["precision"][man["stage"]] = man.get("matmul_precision", "highest")
        for col, (stage, key) in FIELDS.items():
            if stage == man["stage"] and key in man.get("metrics", {}):
                rec[col] = man["metrics"][key]
    return runs


def main() -> None:
    homes = [Path(a) for a in sys.argv[1:]]
    if len(homes) != 2:
        raise SystemExit("usage: bench/parity.py HOME_A HOME_B")
    data = {str(h): read(h) for h in homes}
    print(f"{'home':32} {'seed':>4} " + " ".join(f"{c:>10}" for c in FIELDS) + "  precision")
    summary = {}
    for h, runs in data.items():
        for seed, rec in sorted(runs.items()):
            print(f"{Path(h).name:32} {seed:>4} " + " ".join(f"{rec.get(c, float('nan')):10.4g}" for c in FIELDS)
                  + "  " + ",".join(f"{s.removeprefix('train_')}={p}" for s, p in sorted(rec["precision"].items())))
        summary[h] = {}
        for c in FIELDS:
            vals = [r[c] for r in runs.values() if c in r]
            if vals:
                summary[h][c] = {"mean": statistics.fmean(vals), "std": statistics.stdev(vals) if len(vals) > 1 else 0.0,
                                 "min": min(vals), "max": max(vals), "n": len(vals), "values": vals}
    a, b = (summary[str(h)] for h in homes)
    print("mean ± std over seeds:")
    for h in homes:
        s = summary[str(h)]
        print(f"  {h.name:30} " + "  ".join(f"{c} {s[c]['mean']:.4g}±{s[c]['std']:.2g}" for c in FIELDS if c in s))
    within = {c: a[c]["min"] <= b[c]["mean"] <= a[c]["max"] for c in FIELDS if c in a and c in b}
    print("second's mean within the first's seed range: " + ", ".join(f"{c} {'yes' if v else 'no'}" for c, v in within.items()))
    print(json.dumps({"homes": [str(h) for h in homes], "runs": data, "summary": summary, "within_range": within}))


if __name__ == "__main__":
    main()
