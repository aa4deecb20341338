"""A report's runs as plain files, and runs read back from an earlier report (`combou report --include`).

A report writes `evals.csv` beside `runs.csv`: one row per evaluation of every run (its epoch,
normalized score, return, and q/push_up where that epoch logged one), so that a report folder holds
every number its tables and curves were made from. A study can span machines or outlive an MLflow
store: `combou report --include DIR` adds DIR's runs that this store does not have, from DIR's
`runs.csv` and, where it has them, their curves from `evals.csv`. A run in both is taken from the
store. `combou report --include-at POINT DIR` reads DIR's runs without a sweep point as runs of the
sweep point POINT (a sweep whose point is another grid's default reuses that grid's runs). An
included run without evaluation rows keeps its `runs.csv` final and best and has no curve
(reports written before `evals.csv` existed). Only CSV is read: nothing is unpickled.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Iterable, Optional

import numpy as np

from combou_core.errors import CombouError

from .records import EXTRA_FIELDS, RETURN_UNIT, RunRecord, point_label

EVALS_CSV_FIELDS = ("env", "variant", "seed", "sweep", "mlflow_run_id", "epoch", "normalized_score", "return",
                    "q_push_up")
_NEEDED = ("env", "variant", "seed", "final", "best", "mlflow_run_id")


def write_evals(recs: Iterable, path: Path) -> None:
    """Every evaluation of every run (RunRecords), all of it, whatever the collapse rule cut; a run
    scored in returns (no reference returns for its env) has its normalized_score cells blank."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=EVALS_CSV_FIELDS)
        w.writeheader()
        for r in recs:
            q = dict(zip(r.push_up[0].tolist(), r.push_up[1].tolist()))
            for e, s, ret in zip(r.epochs.tolist(), r.scores.tolist(), r.returns.tolist()):
                w.writerow({"env": r.env, "variant": r.variant, "seed": r.seed, "sweep": r.point,
                            "mlflow_run_id": r.run_id, "epoch": int(e), "return": ret,
                            "normalized_score": "" if r.unit == RETURN_UNIT else s,
                            "q_push_up": q.get(e, "")})


def _read_csv(path: Path, needed: tuple[str, ...]) -> list[dict]:
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            missing = [k for k in needed if k not in (reader.fieldnames or ())]
            if missing:
                raise CombouError(f"--include: {path} is not a report's CSV (no column {', '.join(missing)})")
            return list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise CombouError(f"--include: cannot read {path}: {e}") from None


def _num(row: dict, key: str, path: Path) -> float:
    try:
        return float(row[key])
    except (TypeError, ValueError):
        raise CombouError(f"--include: {path}: {key} = {row.get(key)!r} is not a number "
                          f"({row.get('env')} {row.get('variant')} seed {row.get('seed')})") from None


def included_records(dirs: Iterable[str], have: set[tuple], at: Optional[dict] = None,
                     only: Optional[set[tuple]] = None) -> list:
    """RunRecords for the runs of each report folder in `dirs` whose (env, variant, seed, sweep point)
    is not in `have` (nor in an earlier folder), each marked with the folder it came from (or, for a
    run that folder had itself included, the folder it first came from).

    With `at` (a sweep point, {'data.n_labeled': '10000'}: `--include-at`), only the folder's runs
    without a sweep point are read, as runs of that point, and with `only` ({(env, variant, seed)})
    only those the grid has at other points: a sweep point that is another grid's default, such as the
    main grid's 10k labels in a label-budget sweep, is reused rather than trained again."""
    out, seen = [], set(have)
    for d in dirs:
        folder = Path(d)
        runs_path = folder / "runs.csv"
        if not runs_path.is_file():
            raise CombouError(f"--include: no runs.csv in {folder} (give a folder `combou report` wrote)")
        rows = _read_csv(runs_path, _NEEDED)
        evals: dict[tuple, list[dict]] = {}  # by the run's identity and MLflow id
        if (folder / "evals.csv").is_file():
            for e in _read_csv(folder / "evals.csv", EVALS_CSV_FIELDS):
                evals.setdefault((e["env"], e["variant"], e["seed"], e["sweep"], e["mlflow_run_id"]), []).append(e)
        for row in rows:
            sweep = dict(sorted((k.removeprefix("sweep."), v) for k, v in row.items() if k.startswith("sweep.") and v))
            own_point = point_label(sweep)  # as the folder's evals.csv names the run
            if at is not None:
                if sweep or (only is not None and (row["env"], row["variant"], row["seed"]) not in only):
                    continue
                sweep = dict(sorted(at.items()))
            try:
                seed = int(row["seed"])
            except ValueError:
                raise CombouError(f"--include: {runs_path}: seed = {row['seed']!r} is not an integer") from None
            ident = (row["env"], row["variant"], seed, tuple(sorted(sweep.items())))
            if ident in seen:
                continue
            seen.add(ident)
            hist = sorted(evals.get((row["env"], row["variant"], row["seed"], own_point, row["mlflow_run_id"]), []),
                          key=lambda e: int(e["epoch"]))
            epochs = np.array([int(e["epoch"]) for e in hist], dtype=int)
            q = [(int(e["epoch"]), _num(e, "q_push_up", folder / "evals.csv")) for e in hist if e["q_push_up"] != ""]
            extra = {k: row.get(k, "") for k in EXTRA_FIELDS}
            window = int(_num(row, "final_window", runs_path)) if row.get("final_window") else 10
            returns = np.array([_num(e, "return", folder / "evals.csv") for e in hist])
            # an env without reference returns wrote no normalized scores: its scores are the returns
            unit = RETURN_UNIT if hist and all(e["normalized_score"] == "" for e in hist) else RunRecord.unit
            scores = returns if unit == RETURN_UNIT else \
                np.array([_num(e, "normalized_score", folder / "evals.csv") for e in hist])
            rec = RunRecord(row["env"], row["variant"], seed, row["mlflow_run_id"], epochs, scores, returns, window,
                            push_up=(np.array([e for e, _ in q], dtype=int), np.array([v for _, v in q])),
                            ref_return=_num(row, "ref_data_return", runs_path) if row.get("ref_data_return") else None,
                            extra=extra, sweep=sweep,
                            source=row["source"] if row.get("source") not in (None, "", "store") else str(folder),
                            error=(row.get("error") or "diverged") if row.get("status") == "diverged" else "",
                            unit=unit)
            if not hist:  # a report from before evals.csv: its numbers, no curve
                rec.summary = {k: row.get(k, "") for k in ("final", "best", "final_return", "best_return",
                                                           "evaluations", "dropped_after_collapse", "q_push_up_last")}
                rec.summary["final"], rec.summary["best"] = _num(row, "final", runs_path), _num(row, "best", runs_path)
            out.append(rec)
    return out
