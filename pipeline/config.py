"""The run configuration: profiles (readable TOML files in pipeline/profiles/), config files (TOML or
YAML) and `--set a.b=value` overrides, merged and validated before anything runs."""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from combou_core.config import (BCConfig, CDSConfig, ComboConfig, ConfigBase, ConfigError, EnsembleConfig, _positive,
                                _require)
from combou_core.precision import MATMUL_PRECISIONS

PROFILES_DIR = Path(__file__).parent / "profiles"


@dataclass(frozen=True)
class DataConfig(ConfigBase):
    labeled_source: str = "expert"
    """Where L comes from: 'expert' (generated with the shipped expert), 'random', 'medium' (the shipped
    medium policy, about a third of the expert's return), 'medium-replay' (that policy's SAC replay
    buffer), 'medium-expert' (half medium, half expert episodes), or a dataset id."""
    unlabeled_source: str = "random"
    """Where U comes from: any source L can come from (rewards are dropped)."""
    n_labeled: int = 10_000
    """Transitions in L."""
    n_unlabeled: int = 1_000_000
    """Transitions in U."""
    seed: int = 0
    """Seed of data generation and the split; shared by all run seeds so they see the same L and U."""

    def __post_init__(self):
        _positive(self, "n_labeled", "n_unlabeled")
        for n in ("labeled_source", "unlabeled_source"):
            v = getattr(self, n)
            _require(isinstance(v, str) and v != "", f"DataConfig.{n}", f"must be 'expert', 'random' or a dataset id, got {v!r}")


@dataclass(frozen=True)
class RunSettings(ConfigBase):
    device: str = "cpu"
    """torch device for training ('cpu', 'cuda', 'cuda:1')."""
    threads: Optional[int] = None
    """torch intra-op threads per stage; null: chosen with the workers (`flows/parallelism.py`; 1 on
    CPU, where one thread per worker and one worker per core ran fastest)."""
    matmul_precision: str = "auto"
    """Float32 matmuls of the training stages (dynamics, reward, COMBO): "highest" (fp32), "bf16"
    (oneDNN's kernels on a CPU with bf16 GEMM kernels: bf16 products on AMX, fp32 ones at ~2.2x MKL's
    rate on AVX512_BF16 alone) or "auto" (bf16 where the CPU has those kernels and learning parity was
    shown, `combou_core/precision.py`). `auto` is in no artifact key, an explicit value is in the
    training stages' keys; each stage's manifest records what it ran with (`matmul_products`)."""
    final_window: int = 100
    """`final/normalized_score` = mean eval score over this many last evaluations (the paper: last 100 of
    1000 epochs, evaluated every epoch)."""
    final_eval_episodes: int = 10
    """Episodes of the evaluation stage after training."""
    milestones: tuple[int, ...] = ()
    """Epochs at which the report reads each run (its final and best up to that epoch), beside the end:
    the budget profile's 100, 300, 1000. Not in any key."""

    batch_seeds: Optional[int] = None
    """COMBO runs of a grid that differ only by seed (one env, variant and sweep point) trained as one
    batched stage call, up to this many per batch (`combou_core/batched.py`); 1: every run alone.
    Each run keeps its own artifact, key (the same as when trained alone), checkpoint and MLflow
    run. null: the grid's choice (`flows/parallelism.py`: on a GPU every seed of a group; on CPU the
    fewest per batch that leave no more batches than workers), except that a run resumed from a
    checkpoint a solo run wrote goes on alone, exactly as it began. Not in any key."""

    def __post_init__(self):
        _positive(self, "final_window", "final_eval_episodes")
        if self.batch_seeds is not None:
            _require(isinstance(self.batch_seeds, int) and not isinstance(self.batch_seeds, bool)
                     and self.batch_seeds >= 1, "RunSettings.batch_seeds",
                     f"must be an integer >= 1 or null, got {self.batch_seeds!r}")
        _require(all(isinstance(m, int) and not isinstance(m, bool) and m > 0 for m in self.milestones),
                 "RunSettings.milestones", f"must be a list of positive epochs, got {list(self.milestones)!r}")
        if self.threads is not None:
            _positive(self, "threads")
        _require(self.matmul_precision in MATMUL_PRECISIONS, "RunSettings.matmul_precision",
                 f"must be one of {list(MATMUL_PRECISIONS)}, got {self.matmul_precision!r}")
        _require(isinstance(self.device, str) and (self.device == "cpu" or self.device.startswith("cuda")),
                 "RunSettings.device", f"must be 'cpu' or 'cuda[:N]', got {self.device!r}")
        if self.device.startswith("cuda"):
            import torch

            _require(torch.cuda.is_available(), "RunSettings.device",
                     f"{self.device!r} asked but torch sees no CUDA device (torch {torch.__version__})")


@dataclass(frozen=True)
class RenderSettings(ConfigBase):
    enabled: bool = False
    """Render each run's final policy: the `render` stage after train_combo writes an MP4 and a GIF of
    the deterministic policy (logged to the run's MLflow artifacts under videos/, embedded in the
    report). Needs offscreen OpenGL: MUJOCO_GL=egl (Debian/Ubuntu package libegl1, the default) or
    osmesa (libosmesa6). Off in every profile: 0.1-0.6 s a 480x480 frame in software on a busy 2-core
    CPU (bench/render.py), so a Hopper episode that survives its 1000 steps takes minutes. The stage has its own key: switching it on or
    off leaves every other stage's key, and so the cache, as it was."""
    episodes: int = 1
    """Episodes per video: the final evaluation's first episodes (the same seeds)."""

    def __post_init__(self):
        _positive(self, "episodes")


@dataclass(frozen=True)
class BCSettings(ConfigBase):
    """Behaviour cloning (variant `bc`). The actor's widths, batch size, epochs, steps per epoch and
    evaluation schedule are the [combo] section's, so BC is trained and evaluated like every method."""

    loss: str = "nll"
    """"nll" (maximum likelihood) or "mse" (squared error of the deterministic action); `BCConfig.loss`."""
    lr: float = 1e-3
    """Adam learning rate."""

    def __post_init__(self):
        BCConfig(loss=self.loss, lr=self.lr)  # validates both, naming the field

    def for_run(self, combo: ComboConfig) -> BCConfig:
        """The BC trainer's config: these settings and [combo]'s actor, batch, budget and evaluation."""
        return BCConfig(loss=self.loss, lr=self.lr, actor_hidden=combo.sac.actor_hidden,
                        batch_size=combo.sac.batch_size, epochs=combo.epochs, steps_per_epoch=combo.steps_per_epoch,
                        eval_episodes=combo.eval_episodes, eval_every=combo.eval_every,
                        checkpoint_every=combo.checkpoint_every)


@dataclass(frozen=True)
class PipelineConfig(ConfigBase):
    profile: str = "custom"
    """Name of the profile this config came from (a tag on every run)."""
    data: DataConfig = field(default_factory=DataConfig)
    """Data sources and sizes."""
    dynamics: EnsembleConfig = field(default_factory=EnsembleConfig)
    """Dynamics model P(Δs | s, a)."""
    reward: EnsembleConfig = field(default_factory=EnsembleConfig)
    """Reward model R(r | s, a)."""
    combo: ComboConfig = field(default_factory=ComboConfig)
    """COMBO actor-critic (and CQL: the variants with no model share)."""
    cds: CDSConfig = field(default_factory=CDSConfig)
    """Conservative Data Sharing (variants cds_uds and combo_cds; enters only their artifact keys)."""
    bc: BCSettings = field(default_factory=BCSettings)
    """Behaviour cloning (variant bc)."""
    run: RunSettings = field(default_factory=RunSettings)
    """Device, threads, evaluation protocol."""
    render: RenderSettings = field(default_factory=RenderSettings)
    """Videos of each run's final policy (off by default)."""
    env_overrides: dict = field(default_factory=dict)
    """Per-env overrides, e.g. {"walker2d": {"combo.rollout.horizon": 1}} (OfflineRL-Kit's settings)."""

    @classmethod
    def from_dict(cls, data: dict[str, Any]):
        data = dict(data)
        overrides = data.pop("env_overrides", {}) or {}
        cfg = super().from_dict(data)
        return cfg.replace(env_overrides=dict(overrides))

    def for_env(self, env: str) -> "PipelineConfig":
        """This config with `env_overrides[env]` applied (validated)."""
        over = self.env_overrides.get(env)
        if not over:
            return self
        d = self.to_dict(complete=True)
        for k, v in over.items():
            set_path(d, k, v)
        return _build(d)

    def to_dict(self, complete: bool = False) -> dict[str, Any]:
        d = super().to_dict(complete)
        d["env_overrides"] = {k: dict(v) for k, v in self.env_overrides.items()}
        return d


def set_path(d: dict, dotted: str, value: Any, flag: str = "--set") -> None:
    keys = dotted.split(".")
    cur = d
    for k in keys[:-1]:
        if not isinstance(cur.get(k), dict):
            raise ConfigError(f"{flag} {dotted}: {k!r} is not a config section")
        cur = cur[k]
    if keys[-1] not in cur:
        raise ConfigError(f"{flag} {dotted}: unknown key {keys[-1]!r}; known here: {sorted(cur)}")
    if isinstance(cur[keys[-1]], dict) and keys[-1] != "env_overrides":
        raise ConfigError(f"{flag} {dotted}: {keys[-1]!r} is a config section, not a setting")
    cur[keys[-1]] = value


def set_for_every_env(d: dict, dotted: str, value: Any, flag: str = "--set") -> None:
    """`set_path`, and the key dropped from every env's `env_overrides`: a value given on the command
    line (`--set`, `--sweep`) applies to every env, winning over the profile's per-env settings."""
    set_path(d, dotted, value, flag)
    for over in (d.get("env_overrides") or {}).values():
        over.pop(dotted, None)


def parse_value(text: str) -> Any:
    """'1.0' -> 1.0, 'true' -> True, '[1, 2]' -> [1, 2], 'null' -> None, anything else a string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        low = text.lower()
        if low in ("true", "false"):
            return low == "true"
        if low in ("none", "null"):
            return None
        return text


def _read_file(path: Path) -> dict:
    if not path.exists():
        raise ConfigError(f"config file {path} does not exist")
    try:
        if path.suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(path.read_text()) or {}
        else:
            data = tomllib.loads(path.read_text())
    except Exception as e:  # noqa: BLE001 - any parse failure is the user's file
        raise ConfigError(f"config file {path}: cannot parse ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: top level must be a table")
    return data


def _merge(base: dict, over: dict, where: str = "") -> dict:
    out = dict(base)
    for k, v in over.items():
        if k not in out and k != "env_overrides":
            raise ConfigError(f"config: unknown key {where + k!r}; known: {sorted(base)}")
        out[k] = _merge(out[k], v, f"{where}{k}.") if isinstance(v, dict) and isinstance(out.get(k), dict) \
            and k != "env_overrides" else v
    return out


def available_profiles() -> list[str]:
    return sorted(p.stem for p in PROFILES_DIR.glob("*.toml"))


def load_config(profile: str = "smoke", files: tuple[str, ...] = (), overrides: tuple[str, ...] = (),
                sweep_ok: bool = False) -> PipelineConfig:
    """Profile, then config files in order, then `--set` overrides (a `--set` key applies to every env:
    it replaces that key in `env_overrides`); validated as a whole. A file's
    `[sweep]` table is left to `pipeline.sweep` (a grid); elsewhere (`sweep_ok` false) it is an error."""
    ppath = PROFILES_DIR / f"{profile}.toml"
    if not ppath.exists():
        raise ConfigError(f"unknown profile {profile!r}: choose from {', '.join(available_profiles())}")
    d = PipelineConfig().to_dict(complete=True)
    d = _merge(d, _read_file(ppath))
    d["profile"] = profile
    for f in files:
        data = _read_file(Path(f))
        if "sweep" in data and not sweep_ok:
            raise ConfigError(f"config file {f} has a [sweep] table: sweeps run with `combou grid`")
        data.pop("sweep", None)
        d = _merge(d, data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. combo.cql_weight=1.0")
        k, v = item.split("=", 1)
        set_for_every_env(d, k.strip(), parse_value(v.strip()))
    cfg = _build(d)
    for env in cfg.env_overrides:
        cfg.for_env(env)  # validate every env's variant of the config now, not mid-grid
    return cfg


def _build(d: dict) -> PipelineConfig:
    try:
        return check_types(PipelineConfig.from_dict(d))
    except TypeError as e:
        raise ConfigError(f"config: {e}") from None


def flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    """{'combo': {'sac': {'gamma': .99}}} -> {'combo.sac.gamma': .99} (MLflow params)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_types(cfg: PipelineConfig) -> PipelineConfig:
    """Dataclasses don't check types; catch the common mistake of a string where a number goes."""
    import dataclasses
    import typing

    def walk(obj, where):
        hints = typing.get_type_hints(type(obj))
        for f in dataclasses.fields(obj):
            v, h = getattr(obj, f.name), hints[f.name]
            name = f"{where}{f.name}"
            if isinstance(v, ConfigBase):
                walk(v, name + ".")
            elif h is int and (isinstance(v, bool) or not isinstance(v, int)):
                raise ConfigError(f"{name}: expected an integer, got {v!r}")
            elif h is float and (isinstance(v, bool) or not isinstance(v, (int, float))):
                raise ConfigError(f"{name}: expected a number, got {v!r}")
            elif h is bool and not isinstance(v, bool):
                raise ConfigError(f"{name}: expected true or false, got {v!r}")
            elif h is str and not isinstance(v, str):
                raise ConfigError(f"{name}: expected a string, got {v!r}")

    walk(cfg, "")
    return cfg
