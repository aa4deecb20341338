"""Typed, validated configuration for every algorithm in the core.

Each config is a frozen dataclass with a docstring under every field. `__post_init__` validates, so a
bad value fails when the config is built, before any compute, with a message naming the field.
`to_dict` / `from_dict` round-trip through plain JSON-able dicts (nested configs included).
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any, Optional

from .errors import CombouError


class ConfigError(CombouError):
    """A configuration value is out of range or of the wrong kind."""


def _require(ok: bool, name: str, message: str) -> None:
    if not ok:
        raise ConfigError(f"{name}: {message}")


def _number(obj: Any, n: str) -> Any:
    """The field's value, or a ConfigError if it is not a number (a string from `--set` that did not
    parse as one says so, not "must be > 0")."""
    v = getattr(obj, n)
    _require(isinstance(v, (int, float)) and not isinstance(v, bool), f"{type(obj).__name__}.{n}",
             f"must be a number, got {v!r}")
    return v


def _positive(obj: Any, *names: str) -> None:
    for n in names:
        v = _number(obj, n)
        _require(v > 0, f"{type(obj).__name__}.{n}", f"must be > 0, got {v!r}")


def _non_negative(obj: Any, *names: str) -> None:
    for n in names:
        v = _number(obj, n)
        _require(v >= 0, f"{type(obj).__name__}.{n}", f"must be >= 0, got {v!r}")


def _fraction(obj: Any, *names: str, open_low: bool = False) -> None:
    for n in names:
        v = _number(obj, n)
        ok = 0 < v <= 1 if open_low else 0 <= v <= 1
        _require(ok, f"{type(obj).__name__}.{n}", f"must be in {'(0, 1]' if open_low else '[0, 1]'}, got {v!r}")


class ConfigBase:
    """Dict round-trip for nested frozen dataclasses."""

    OMITTED_AT_DEFAULT: tuple[str, ...] = ()
    """Fields added after artifacts were keyed: `to_dict` leaves them out while they hold their default,
    so every key computed before they existed stays the same (a missing field reads back as its default)."""

    def to_dict(self, complete: bool = False) -> dict[str, Any]:
        """The config as plain data; `complete` keeps the OMITTED_AT_DEFAULT fields too (the table of
        every known key that config files and `--set` are checked against)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            if not complete and f.name in self.OMITTED_AT_DEFAULT and v == f.default:
                continue
            out[f.name] = v.to_dict(complete) if isinstance(v, ConfigBase) else (list(v) if isinstance(v, tuple) else v)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]):
        hints = typing.get_type_hints(cls)
        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = set(data) - names
        if unknown:
            raise ConfigError(f"{cls.__name__}: unknown field(s) {sorted(unknown)}; known: {sorted(names)}")
        kwargs: dict[str, Any] = {}
        for name, value in data.items():
            hint = hints[name]
            if isinstance(hint, type) and issubclass(hint, ConfigBase):
                if not isinstance(value, dict):
                    raise ConfigError(f"{cls.__name__}.{name}: expected a table, got {value!r}")
                value = hint.from_dict(value)
            elif isinstance(value, list):
                value = tuple(value)
            kwargs[name] = value
        return cls(**kwargs)

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]


@dataclass(frozen=True)
class SACConfig(ConfigBase):
    actor_hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the tanh-Gaussian actor."""
    critic_hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths of each of the twin critics."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critics."""
    alpha_lr: float = 3e-4
    """Adam learning rate of log(alpha) when `auto_alpha` is on."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak rate of the target critics."""
    init_alpha: float = 1.0
    """Initial entropy temperature."""
    auto_alpha: bool = True
    """Tune alpha to hold the policy entropy at `target_entropy` (default −|A|)."""
    target_entropy: Optional[float] = None
    """Target entropy; None means −|A|."""
    deterministic_backup: bool = False
    """Leave the entropy term out of the TD target (OfflineRL-Kit's COMBO does)."""
    batch_size: int = 256
    """Transitions per gradient step."""
    num_critics: int = 2
    """Critics in the ensemble; the TD target takes their minimum."""

    def __post_init__(self):
        _positive(self, "actor_lr", "critic_lr", "alpha_lr", "init_alpha", "batch_size", "num_critics")
        _fraction(self, "gamma", "tau")
        for n in ("actor_hidden", "critic_hidden"):
            v = getattr(self, n)
            _require(len(v) > 0 and all(isinstance(h, int) and h > 0 for h in v), f"SACConfig.{n}",
                     f"must be a non-empty list of positive ints, got {v!r}")


@dataclass(frozen=True)
class EnsembleConfig(ConfigBase):
    """A probabilistic MLP ensemble (the dynamics model P and the reward model R)."""

    ensemble_size: int = 7
    """Members trained, each on its own bootstrap of the data."""
    elites: int = 5
    """Members with the lowest holdout error used for prediction."""
    hidden: tuple[int, ...] = (200, 200, 200, 200)
    """Hidden layer widths (Swish activations)."""
    weight_decay: tuple[float, ...] = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
    """L2 decay per layer (one per hidden layer plus the output layer)."""
    lr: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 256
    """Minibatch per member."""
    holdout_fraction: float = 0.2
    """Share of each data source held out for early stopping and elite selection ..."""
    max_holdout: int = 1000
    """... capped at this many transitions per source."""
    max_epochs: int = 200
    """Hard cap on training epochs."""
    patience: int = 5
    """Stop after this many epochs in which no member improves its holdout loss by > `improvement`."""
    improvement: float = 0.01
    """Relative holdout improvement that counts as progress."""
    labeled_fraction: Optional[float] = 0.5
    """When training on L∪U: share of every batch drawn from L (L is upsampled). None: proportional."""
    epoch_size: Optional[int] = None
    """Samples per member per epoch; None: the training-set size."""
    logvar_loss_coef: float = 0.01
    """Weight of (Σ max_logvar − Σ min_logvar) in the loss (keeps the soft bounds tight)."""

    def __post_init__(self):
        _positive(self, "ensemble_size", "elites", "lr", "batch_size", "max_holdout", "max_epochs", "patience")
        _non_negative(self, "improvement", "logvar_loss_coef")
        _require(self.elites <= self.ensemble_size, "EnsembleConfig.elites",
                 f"must be <= ensemble_size ({self.ensemble_size}), got {self.elites}")
        _require(0 < self.holdout_fraction < 1, "EnsembleConfig.holdout_fraction",
                 f"must be in (0, 1), got {self.holdout_fraction!r}")
        _require(len(self.weight_decay) == len(self.hidden) + 1, "EnsembleConfig.weight_decay",
                 f"needs {len(self.hidden) + 1} values (hidden layers + output), got {len(self.weight_decay)}")
        _require(all(w >= 0 for w in self.weight_decay), "EnsembleConfig.weight_decay", "must be >= 0")
        if self.labeled_fraction is not None:
            _require(0 < self.labeled_fraction < 1, "EnsembleConfig.labeled_fraction",
                     f"must be in (0, 1) or null, got {self.labeled_fraction!r}")
        if self.epoch_size is not None:
            _positive(self, "epoch_size")


REWARD_ESTIMATES = ("sample", "elite_mean")  # RolloutConfig.reward
PUSH_DOWN_STATES = ("batch", "variant")  # ComboConfig.push_down_states


@dataclass(frozen=True)
class RolloutConfig(ConfigBase):
    start_states: int = 50_000
    """Real states branched from per rollout round."""
    horizon: int = 5
    """Model steps per branch."""
    every: int = 1000
    """Gradient steps between rollout rounds."""
    retain: int = 5
    """Rounds the model buffer keeps (capacity = start_states · horizon · retain)."""
    reward: str = "sample"
    """Model rewards: "sample" draws from a uniformly chosen elite of R, as the reference COMBO/MOPO
    models do for their joint (reward, Δs) output; "elite_mean" averages R's elites' means (less
    variance, but every elite runs on every row: elites× the reward model's rollout cost)."""

    def __post_init__(self):
        _positive(self, "start_states", "horizon", "every", "retain")
        _require(self.reward in REWARD_ESTIMATES, "RolloutConfig.reward",
                 f"must be one of {list(REWARD_ESTIMATES)}, got {self.reward!r}")


CONSERVATIVE_FORMS = ("full", "triplets")  # ComboConfig.conservative_form


@dataclass(frozen=True)
class ComboConfig(ConfigBase):
    OMITTED_AT_DEFAULT = ("conservative_form", "schedule_epochs")

    sac: SACConfig = field(default_factory=lambda: SACConfig(
        actor_hidden=(256, 256, 256), critic_hidden=(256, 256, 256), actor_lr=1e-4, critic_lr=3e-4,
        alpha_lr=1e-4, deterministic_backup=True))
    """Actor-critic settings (OfflineRL-Kit's COMBO defaults)."""
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    """Model rollouts."""
    cql_weight: float = 5.0
    """Weight of the conservative term."""
    temperature: float = 1.0
    """Temperature of the push-down logsumexp."""
    push_down_states: str = "batch"
    """Where the conservative term pushes Q down. "batch": at every state of the critic batch (real and
    model rows alike; OfflineRL-Kit's default `rho_s = "mix"`, the paper's COMBO base), so L's own
    states are pushed down too and only the push-up pairs' data holds them up. "variant": only at the
    states of the variant's `push_down` sources (model; model ∪ U for v3), the strict reading of the
    paper's formula. The push-up pairs are the variant's `push_up` sources either way."""
    num_repeat: int = 10
    """Actions of each kind (uniform, π(s), π(s')) per push-down state: the logsumexp runs over 3×this."""
    conservative_form: str = "full"
    """How the push-down logsumexp groups the sampled values. "full": over all 3×`num_repeat` values of a
    state (the formula in the papers). "triplets": over the 3 values (uniform, π(s), π(s′)) of each repeat
    index r, averaged over r and the states: what OfflineRL-Kit, the code behind the paper's numbers,
    computes, because the reshape that should group a state's values is never assigned. A softer push-down."""
    epochs: int = 1000
    """Training epochs."""
    schedule_epochs: Optional[int] = None
    """The horizon of everything scheduled over the run (the actor's cosine), in epochs; None: `epochs`.
    A run with `epochs` < `schedule_epochs` is the first part of the longer run: `epochs=100,
    schedule_epochs=1000` is the first tenth of the paper's run, and the same settings with a larger
    `epochs` continue it (`pipeline/stages.py`: a run extends the longest finished prefix)."""
    steps_per_epoch: int = 1000
    """Gradient steps per epoch."""
    eval_episodes: int = 10
    """Evaluation episodes after each epoch (0 disables evaluation)."""
    eval_every: int = 1
    """Evaluate every this many epochs (and always after the last)."""
    actor_lr_cosine: bool = True
    """Cosine-anneal the actor learning rate over `schedule_epochs` (to zero at its end)."""
    checkpoint_every: int = 10
    """Epochs between checkpoints (when a checkpoint path is given)."""
    max_abs_q: float = 1e6
    """Divergence guard: |Q| above this (or any non-finite value) stops training."""
    cuda_graphs: bool = False
    """Capture the gradient step (batch sampling, critics, actor, alpha, target update) once as a CUDA
    graph and replay it, removing the per-kernel launch cost; recaptured when a buffer's size changes.
    Needs a CUDA device (the trainer refuses it on CPU). Same math as the eager step; the random
    draws differ from an eager run's (graph-safe RNG offsets)."""

    def __post_init__(self):
        _non_negative(self, "cql_weight", "eval_episodes")
        _positive(self, "temperature", "num_repeat", "epochs", "steps_per_epoch", "eval_every",
                  "checkpoint_every", "max_abs_q")
        _require(self.push_down_states in PUSH_DOWN_STATES, "ComboConfig.push_down_states",
                 f"must be one of {list(PUSH_DOWN_STATES)}, got {self.push_down_states!r}")
        _require(isinstance(self.cuda_graphs, bool), "ComboConfig.cuda_graphs",
                 f"must be true or false, got {self.cuda_graphs!r}")
        _require(self.conservative_form in CONSERVATIVE_FORMS, "ComboConfig.conservative_form",
                 f"must be one of {list(CONSERVATIVE_FORMS)}, got {self.conservative_form!r}")
        if self.schedule_epochs is not None:
            _positive(self, "schedule_epochs")
            _require(isinstance(self.schedule_epochs, int) and self.schedule_epochs >= self.epochs,
                     "ComboConfig.schedule_epochs", f"must be an integer >= epochs ({self.epochs}): a run cannot "
                     f"train past its schedule's end, got {self.schedule_epochs!r}")

    @property
    def horizon(self) -> int:
        """The epochs the schedule spans: `schedule_epochs`, or `epochs` when it is not set."""
        return self.schedule_epochs if self.schedule_epochs is not None else self.epochs


CDS_RULES = ("percentile", "top_fraction")  # CDSConfig.rule
CDS_WEIGHTS = ("hard", "soft")  # CDSConfig.weights


@dataclass(frozen=True)
class CDSConfig(ConfigBase):
    """Conservative Data Sharing: which of U's rows enter a critic batch (variants with u_filter = cds;
    the rule is written out in `cds.py`)."""

    rule: str = "percentile"
    """"percentile" (the CDS paper's rule): a U row is kept where the critic's Q at it is at least the
    `percentile`-th percentile of the critic's Q at the batch's L rows. "top_fraction" (the public
    UTDS code): `oversample` times the batch's U rows are drawn from U and the 1/`oversample` of them
    with the highest Q are kept (with oversample 10, the top 10%), so the batch keeps its U share."""
    percentile: float = 50.0
    """The percentile (0-100) of Q on L's rows that a U row must reach (rule "percentile"). The papers
    treat it as a hyperparameter; 50 (L's median) is our default."""
    weights: str = "hard"
    """"hard": a U row's weight is 1 if it passes, else 0. "soft" (rule "percentile" only; ours, not
    the papers'): σ((Q − threshold) / (soft_scale · std of Q on L's rows)), a smooth version of the
    same cut. The weights scale the row's TD error, its push-down and push-up terms and its actor
    and α losses; every mean over the batch is then a weighted mean."""
    soft_scale: float = 1.0
    """Width of the soft cut, in standard deviations of Q on the batch's L rows (weights "soft")."""
    oversample: int = 10
    """Candidates drawn from U per U row of the batch (rule "top_fraction")."""

    def __post_init__(self):
        _require(self.rule in CDS_RULES, "CDSConfig.rule", f"must be one of {list(CDS_RULES)}, got {self.rule!r}")
        _require(self.weights in CDS_WEIGHTS, "CDSConfig.weights",
                 f"must be one of {list(CDS_WEIGHTS)}, got {self.weights!r}")
        _require(isinstance(self.percentile, (int, float)) and not isinstance(self.percentile, bool)
                 and 0 <= self.percentile <= 100, "CDSConfig.percentile", f"must be in [0, 100], got {self.percentile!r}")
        _positive(self, "soft_scale", "oversample")
        _require(isinstance(self.oversample, int), "CDSConfig.oversample", f"must be an integer, got {self.oversample!r}")
        _require(not (self.weights == "soft" and self.rule != "percentile"), "CDSConfig.weights",
                 f"soft weights need rule = percentile (top_fraction keeps a fixed number of rows), got rule {self.rule!r}")


BC_LOSSES = ("nll", "mse")  # BCConfig.loss


@dataclass(frozen=True)
class BCConfig(ConfigBase):
    """Behaviour cloning: the tanh-Gaussian actor fit to the labeled data's actions."""

    loss: str = "nll"
    """"nll": maximum likelihood, −log π(a|s) of the data's action under the tanh-squashed Gaussian.
    "mse": squared error between the deterministic action scale·tanh(μ(s)) + bias and the data's."""
    lr: float = 1e-3
    """Adam learning rate."""
    actor_hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the actor."""
    batch_size: int = 256
    """Transitions per gradient step."""
    epochs: int = 1000
    """Training epochs."""
    steps_per_epoch: int = 1000
    """Gradient steps per epoch."""
    eval_episodes: int = 10
    """Evaluation episodes after each evaluated epoch (0 disables evaluation)."""
    eval_every: int = 1
    """Evaluate every this many epochs (and always after the last)."""
    checkpoint_every: int = 10
    """Epochs between checkpoints (when a checkpoint path is given)."""

    def __post_init__(self):
        _require(self.loss in BC_LOSSES, "BCConfig.loss", f"must be one of {list(BC_LOSSES)}, got {self.loss!r}")
        _positive(self, "lr", "batch_size", "epochs", "steps_per_epoch", "eval_every", "checkpoint_every")
        _non_negative(self, "eval_episodes")
        _require(len(self.actor_hidden) > 0 and all(isinstance(h, int) and h > 0 for h in self.actor_hidden),
                 "BCConfig.actor_hidden", f"must be a non-empty list of positive ints, got {self.actor_hidden!r}")


@dataclass(frozen=True)
class OnlineSACConfig(ConfigBase):
    """Online SAC, used to train the expert policies that produce labeled data."""

    sac: SACConfig = field(default_factory=SACConfig)
    """Actor-critic settings."""
    total_steps: int = 300_000
    """Environment steps."""
    start_steps: int = 5_000
    """Uniform-random steps before learning starts."""
    buffer_size: int = 1_000_000
    """Replay capacity."""
    eval_every: int = 10_000
    """Env steps between evaluations."""
    eval_episodes: int = 5
    """Episodes per evaluation."""
    checkpoint_every: int = 10_000
    """Env steps between checkpoints (taken at the next episode end, so a resume is exact)."""

    def __post_init__(self):
        _positive(self, "total_steps", "buffer_size", "eval_every", "eval_episodes", "checkpoint_every")
        _non_negative(self, "start_steps")
