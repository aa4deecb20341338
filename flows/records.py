"""A report's runs as records (`RunRecord`) and what every part of a report says about them the same
way: a sweep point's label, mean ± std over seeds, the unit of an env's scores, the smoothing of a
curve, the paper's collapse rule. `report`, `report_files` and `sweep_report` read these from here.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from combou_core.errors import CombouError
from combou_core.evaluation import final_and_best

RETURN_UNIT = "episode return"
RUNS_CSV_FIELDS = ("env", "variant", "seed", "profile", "budget", "final", "best", "final_return", "best_return", "evaluations",
                   "dropped_after_collapse", "final_window", "combo_seconds", "q_push_up_last",
                   "ref_data_return", "mlflow_run_id", "artifact_train_combo", "artifact_train_dynamics",
                   "artifact_train_reward", "artifact_train_bc", "sha256_policy", "sha256_L", "sha256_U",
                   "cpu", "source", "status", "error")
CONTENT_FIELDS = ("sha256_policy", "sha256_L", "sha256_U")
ARTIFACT_STAGES = ("train_combo", "train_dynamics", "train_reward", "train_bc")  # tagged `artifact.<stage>`
# RunRecord.extra: the runs.csv columns a run carries as they are (the store's, or an included report's)
EXTRA_FIELDS = ("profile", "budget", "combo_seconds", *(f"artifact_{s}" for s in ARTIFACT_STAGES), *CONTENT_FIELDS,
                "cpu")
PAPER_GRADIENT_STEPS = 1000 * 1000  # the paper's budget: 1000 epochs x 1000 gradient steps (profile `paper`)


@dataclass(frozen=True)
class CollapseRule:
    """The paper's Hopper rule, explicit (see the module docstring). Never applied by default."""

    envs: tuple[str, ...] = ("hopper",)
    fraction: float = 0.5
    min_best: float = 20.0

    def __post_init__(self):
        if not 0 < self.fraction < 1:
            raise CombouError(f"collapse fraction must be in (0, 1), got {self.fraction}")

    def cut(self, scores: np.ndarray) -> int:
        """How many leading evaluations to keep (len(scores) when the curve never collapses)."""
        best = -np.inf
        for i, s in enumerate(smooth(scores)):
            best = max(best, s)
            if best >= self.min_best and s < self.fraction * best:
                return i
        return len(scores)

    def describe(self) -> str:
        return (f"collapse rule applied on {', '.join(self.envs)}: evaluations from the first one whose smoothed "
                f"score fell below {self.fraction:g} x the run's running best (once that best was >= "
                f"{self.min_best:g}) are dropped")


@dataclass
class RunRecord:
    env: str
    variant: str
    seed: int
    run_id: str
    epochs: np.ndarray
    scores: np.ndarray
    returns: np.ndarray
    final_window: int
    keep: int = -1
    """Evaluations kept (all unless the collapse rule cut the curve)."""
    push_up: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros(0))
    """(epochs, q/push_up) for the Q plot."""
    ref_return: Optional[float] = None
    """ref/data_return: L's discounted Monte-Carlo return."""
    extra: dict = field(default_factory=dict)
    sweep: dict = field(default_factory=dict)
    """The run's sweep point as tagged: {'data.n_labeled': '1000'} ({} without a sweep)."""
    source: str = ""
    """'' for a run of this MLflow store; the report folder it was read from (`--include`) otherwise."""
    unit: str = "normalized score"
    """What `scores` hold: the D4RL normalized score, or RETURN_UNIT for an env without reference returns
    (`combou_core/envs.py` REF_RETURNS), whose runs log only eval/return."""
    summary: Optional[dict] = None
    """An included run without evaluation rows: its runs.csv numbers (final, best, ...), used as they are."""
    error: str = ""
    """Why a diverged run stopped ('' for a finished one)."""

    @property
    def diverged(self) -> bool:
        return bool(self.error)

    @property
    def origin_mark(self) -> str:
        """Table 1's mark of where the run was read: '' from this store, † from an earlier report with its
        evaluation rows, ‡ from one without them (its numbers alone)."""
        return "" if not self.source else "‡" if self.summary else "†"

    @property
    def diverged_at(self) -> str:
        m = re.search(r"diverged at epoch (\d+)", self.error)
        return f"diverged at epoch {m.group(1)}" if m else "diverged"

    def __post_init__(self):
        if self.keep < 0:
            self.keep = len(self.scores)

    @property
    def final(self) -> float:
        if self.summary:
            return self.summary["final"]
        return final_and_best(self.scores[: self.keep], self.final_window)[0]

    @property
    def best(self) -> float:
        if self.summary:
            return self.summary["best"]
        return final_and_best(self.scores[: self.keep], self.final_window)[1]

    def row(self) -> dict:
        q = self.push_up[1]
        if self.summary:
            numbers = dict(self.summary)
        else:
            final_r, best_r = final_and_best(self.returns[: self.keep], self.final_window)
            numbers = {"final": round(self.final, 3), "best": round(self.best, 3), "final_return": round(final_r, 2),
                       "best_return": round(best_r, 2), "evaluations": len(self.scores),
                       "dropped_after_collapse": len(self.scores) - self.keep,
                       "q_push_up_last": round(float(q[-1]), 2) if len(q) else ""}
        numbers = {k: "" if isinstance(v, float) and v != v else v for k, v in numbers.items()}  # NaN: no evaluation
        return {"env": self.env, "variant": self.variant, "seed": self.seed, **numbers,
                "final_window": self.final_window, "mlflow_run_id": self.run_id,
                "ref_data_return": round(self.ref_return, 2) if self.ref_return is not None else "", **self.extra,
                "source": self.source or "store", "status": "diverged" if self.error else "finished",
                "error": self.error, **{f"sweep.{k}": v for k, v in self.sweep.items()}}

    @property
    def ident(self) -> tuple:
        return (self.env, self.variant, self.seed, tuple(sorted(self.sweep.items())))

    @property
    def point(self) -> str:
        """'data.n_labeled=1000' ('' without a sweep)."""
        return point_label(self.sweep)


def point_label(sweep: dict) -> str:
    """A sweep point as the report names it: 'data.n_labeled=1000, ...' ('' without a sweep)."""
    return ", ".join(f"{k}={v}" for k, v in sweep.items())


def smooth(y: np.ndarray, weight: float = 0.6) -> np.ndarray:
    """TensorBoard-style exponential moving average (the paper's curves are smoothed this way)."""
    out, last = np.empty(len(y), dtype=float), None
    for i, v in enumerate(y):
        last = v if last is None else weight * last + (1 - weight) * v
        out[i] = last
    return out


def mean_std(vals: list[float]) -> str:
    """mean ± std over seeds; one seed's value alone (a std of 0.0 would read as a measured spread)."""
    if len(vals) == 1:
        return f"{vals[0]:.1f}"
    return f"{np.mean(vals):.1f} ± {np.std(vals):.1f}" if vals else "—"


def unit_of(recs: list[RunRecord], env: str) -> str:
    """What the scores of `env`'s runs are (RunRecord.unit): returns where any run has no normalized score."""
    return RETURN_UNIT if any(r.unit == RETURN_UNIT for r in recs if r.env == env) else RunRecord.unit


def budget_of(params: dict) -> tuple[str, int]:
    """A run's training budget from its MLflow params: ('3 epochs x 50 steps, actor 32x32, critic 32x32,
    models 64x64', its gradient steps); ('', 0) for a run that did not log them (BC logs no combo.sac)."""
    def net(key: str) -> str:
        return "x".join(p.strip() for p in params.get(key, "").strip("[]").split(",") if p.strip())

    try:
        epochs, steps = int(float(params["combo.epochs"])), int(float(params["combo.steps_per_epoch"]))
    except (KeyError, ValueError):
        return "", 0
    nets = [f"{what} {net(key)}" for what, key in (("actor", "combo.sac.actor_hidden"), ("critic", "combo.sac.critic_hidden"),
                                                   ("models", "dynamics.hidden")) if net(key)]
    return ", ".join([f"{epochs} epochs x {steps} steps", *nets]), epochs * steps
