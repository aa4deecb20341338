"""Sweeps: any config key as a grid axis, from `--sweep KEY=V1,V2,...` or a `[sweep]` table.

A sweep is a list of axes (key, values); its points are their cartesian product, each a whole config
(the base config with the point's values set), built and validated before anything runs. The grid
multiplies the points by env × variant × seed. Stages shared by several points are computed once
because a stage's key hashes only the config that stage reads (`pipeline.plan.plan_run`): a
`combo.cql_weight` sweep shares the data, dynamics and reward models, a `data.n_labeled` sweep the
generated U data.

Values are parsed like `--set` values; an integer given for a float setting is made a float, so
`--sweep combo.cql_weight=1,5` and a config file's `cql_weight = 1.0` are the same experiment (and
the same artifact). A swept value applies to every env: it replaces that key in `env_overrides`.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import typing
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Optional

from combou_core.config import ConfigBase, ConfigError

from .config import PipelineConfig, _build, _read_file, parse_value, set_for_every_env

NOT_IN_KEYS = ("run.device", "run.threads", "run.batch_seeds")
"""Settings that change speed, not the experiment: in no artifact key, so their points would be the same runs."""


def split_values(text: str) -> list[str]:
    """'1,2,[3, 4]' -> ['1', '2', '[3, 4]']: commas inside brackets or quotes do not split."""
    out, depth, quote, cur = [], 0, "", ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur.strip())
            cur = ""
            continue
        cur += ch
    out.append(cur.strip())
    return out


def parse_sweep_arg(item: str) -> tuple[str, list[Any]]:
    """'data.n_labeled=1000,10000' -> ('data.n_labeled', [1000, 10000])."""
    if "=" not in item:
        raise ConfigError(f"--sweep {item!r}: expected KEY=V1,V2,..., e.g. data.n_labeled=1000,10000,100000")
    key, text = (s.strip() for s in item.split("=", 1))
    values = split_values(text)
    if any(v == "" for v in values):
        raise ConfigError(f"--sweep {item!r}: an empty value")
    return key, [parse_value(v) for v in values]


def sweep_table(path: Path) -> list[tuple[str, list[Any]]]:
    """The `[sweep]` table of a config file: `"data.n_labeled" = [1000, 10000]` or nested
    `[sweep.data] n_labeled = [...]`; every leaf a non-empty list of values."""
    table = _read_file(Path(path)).get("sweep")
    if table is None:
        return []
    if not isinstance(table, dict):
        raise ConfigError(f"config file {path}: [sweep] must be a table of KEY = [values]")
    out: list[tuple[str, list[Any]]] = []

    def walk(d: dict, prefix: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            elif isinstance(v, list) and v:
                out.append((f"{prefix}{k}", list(v)))
            else:
                raise ConfigError(f"config file {path}: [sweep] {prefix}{k} must be a non-empty list of values, got {v!r}")

    walk(table, "")
    return out


def _field_type(key: str) -> Any:
    """The declared type of a dotted config key (None if it is not a dataclass field)."""
    cls: Any = PipelineConfig
    hint: Any = None
    for part in key.split("."):
        if not (isinstance(cls, type) and issubclass(cls, ConfigBase)):
            return None
        names = {f.name for f in fields(cls)}
        if part not in names:
            return None
        hint = typing.get_type_hints(cls)[part]
        cls = hint
    return hint


def _coerce(key: str, value: Any) -> Any:
    hint = _field_type(key)
    floaty = hint is float or (typing.get_origin(hint) is typing.Union and float in typing.get_args(hint))
    if floaty and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def format_value(v: Any) -> str:
    """A value as run names and tags show it: 1000, 5.0, medium-replay, [64,64]."""
    return v if isinstance(v, str) else json.dumps(v, separators=(",", ":"))


@dataclass(frozen=True)
class SweepPoint:
    values: tuple[tuple[str, Any], ...]
    """(key, value) per axis, in axis order; empty for a grid without a sweep."""
    config: PipelineConfig
    short: tuple[str, ...] = ()
    """The keys as run names show them (the last part, or the whole key where two axes share it)."""

    @property
    def tags(self) -> dict[str, str]:
        return {f"sweep.{k}": format_value(v) for k, v in self.values}

    @property
    def suffix(self) -> str:
        """'n_labeled=1000' ('' without a sweep): appended to run names and labels."""
        return "-".join(f"{s}={format_value(v)}" for s, (_, v) in zip(self.short, self.values))

    @property
    def identity(self) -> str:
        """Part of a run's MLflow identity: one train_combo artifact may serve several points (a key
        that variant does not read), each of which is its own run."""
        if not self.values:
            return ""
        return hashlib.sha256(json.dumps(self.values, sort_keys=True, default=str).encode()).hexdigest()[:10]


@dataclass(frozen=True)
class Sweep:
    axes: tuple[tuple[str, tuple[Any, ...]], ...] = ()

    def definition(self) -> str:
        """The sweep as one JSON object (the grid's parent run param `sweep`)."""
        return json.dumps({k: list(v) for k, v in self.axes}, separators=(",", ":"))

    def short_names(self) -> tuple[str, ...]:
        last = [k.rsplit(".", 1)[-1] for k, _ in self.axes]
        return tuple(s if last.count(s) == 1 else k for s, (k, _) in zip(last, self.axes))

    def points(self, base: PipelineConfig, flag: str = "--sweep") -> list[SweepPoint]:
        """Every point's config, validated (for each env of `env_overrides` too); the first bad one
        raises a ConfigError naming `flag`, its key and value."""
        if not self.axes:
            return [SweepPoint((), base)]
        short = self.short_names()
        out, seen = [], {}
        for combo in itertools.product(*(vals for _, vals in self.axes)):
            values = tuple((k, v) for (k, _), v in zip(self.axes, combo))
            cfg = _point_config(base, values, flag)
            ident = json.dumps(cfg.to_dict(), sort_keys=True, default=str)
            if ident in seen:
                raise ConfigError(f"--sweep: points {seen[ident]} and {_describe(values)} are the same config")
            seen[ident] = _describe(values)
            out.append(SweepPoint(values, cfg, short))
        return out


def _describe(values) -> str:
    return ", ".join(f"{k}={format_value(v)}" for k, v in values)


def _point_config(base: PipelineConfig, values: tuple[tuple[str, Any], ...], flag: str = "--sweep") -> PipelineConfig:
    d = base.to_dict()
    for key, v in values:
        set_for_every_env(d, key, v, flag=flag)
    try:
        cfg = _build(d)
        for env in cfg.env_overrides:
            cfg.for_env(env)
    except ConfigError as e:
        raise ConfigError(f"{flag} {_describe(values)}: {e}") from None
    return cfg


def build_sweep(axes: list[tuple[str, list[Any]]], flag: str = "--sweep") -> Sweep:
    """Axes in order (a later one for the same key replaces the earlier: `--sweep` over a file's
    `[sweep]`), checked for keys that cannot be swept and values that repeat."""
    merged: dict[str, tuple[Any, ...]] = {}
    for key, values in axes:
        if key in NOT_IN_KEYS:
            raise ConfigError(f"{flag} {key}: it changes speed, not the experiment (it is in no artifact key)")
        if key == "profile" or key.startswith("env_overrides"):
            raise ConfigError(f"{flag} {key}: not a sweepable setting (sweep the setting itself, e.g. combo.rollout.horizon)")
        coerced = tuple(_coerce(key, v) for v in values)
        reps = {format_value(v) for v in coerced if sum(format_value(w) == format_value(v) for w in coerced) > 1}
        if reps:
            raise ConfigError(f"{flag} {key}: value {sorted(reps)[0]} given twice")
        merged.pop(key, None)
        merged[key] = coerced
    return Sweep(tuple(merged.items()))


def load_sweep(files: tuple[str, ...] = (), sweeps: tuple[str, ...] = ()) -> Sweep:
    """The sweep of a launch: the `[sweep]` tables of its config files in order, then `--sweep`s."""
    axes: list[tuple[str, list[Any]]] = []
    for f in files:
        axes += sweep_table(Path(f))
    axes += [parse_sweep_arg(s) for s in sweeps]
    return build_sweep(axes)


def parse_point(text: str, flag: str = "--include-at") -> dict[str, str]:
    """One sweep point, 'data.n_labeled=10000' (several: 'KEY=V,KEY=V'), as runs are tagged with it
    ({'data.n_labeled': '10000'}); each key and value checked as a sweep's are."""
    axes: list[tuple[str, list[Any]]] = []
    for item in split_values(text):
        key, eq, value = (s.strip() for s in item.partition("="))
        if not eq or not key or not value:
            raise ConfigError(f"{flag} {text!r}: expected KEY=VALUE (several: KEY=VALUE,KEY=VALUE), "
                              "e.g. data.n_labeled=10000")
        if any(k == key for k, _ in axes):
            raise ConfigError(f"{flag} {text!r}: {key} given twice")
        axes.append((key, [parse_value(value)]))
    sweep = build_sweep(axes, flag)
    sweep.points(PipelineConfig(), flag)  # every key a setting, every value valid for it
    return {k: format_value(vals[0]) for k, vals in sweep.axes}


def parse_tag_value(text: Optional[str]) -> Any:
    """A `sweep.*` tag back to its value (numbers become numbers, for plotting)."""
    return None if text is None else parse_value(text)
