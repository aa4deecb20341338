"""A grid's plan before anything runs: every run's stage calls, what a dry run reports, which keys a
forced rerun recomputes, and which runs may share a seed batch. Light to import (no Prefect)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from combou_core.errors import CombouError
from combou_core.variants import VARIANTS
from pipeline.config import PipelineConfig
from pipeline.plan import calls_of, plan_calls, plan_run, policy_call
from pipeline.remote import mirror_from_env
from pipeline.runner import CallState, call_state
from pipeline.stages import StageCall
from pipeline.store import ArtifactStore
from pipeline.sweep import Sweep, SweepPoint


def seed_batchable(plans: dict):
    """Each run's policy call with its (env, variant, sweep point): the runs that may share a seed batch."""
    return (((env, variant, point), policy_call(calls)) for (env, variant, _, point), calls in plans.items())


def plan_grid(points: list[SweepPoint], envs: list[str], variants: list[str], seeds: list[int],
               store: ArtifactStore) -> dict[tuple, dict[str, StageCall]]:
    """(env, variant, seed, point index) -> that run's stage calls. A plan that fails (a dataset too
    small for a point's sizes, say) raises naming the point."""
    plans = {}
    for i, p in enumerate(points):
        try:
            for e in envs:
                for v in variants:
                    for s in seeds:
                        plans[(e, v, s, i)] = plan_run(p.config, e, VARIANTS[v], s, store)
        except CombouError as err:
            if not p.values:
                raise
            raise type(err)(f"sweep point {p.suffix}: {err}") from None
    return plans


@dataclass
class PlannedRun:
    env: str
    variant: str
    seed: int
    sweep: str
    """The run's sweep point ('n_labeled=1000'), '' without a sweep."""
    states: list[tuple[StageCall, CallState]]
    """Each of its stage calls once, inputs first, with what running it would do now."""


def dry_run(cfg: PipelineConfig, envs: list[str], variants: list[str], seeds: list[int],
            sweep: Optional[Sweep] = None) -> list[PlannedRun]:
    """What `grid` would do with these arguments, planned as it plans (bad input fails the same way)
    and read from the store without computing, writing or starting anything."""
    store, points, out = ArtifactStore(), (sweep or Sweep()).points(cfg), []
    remote = mirror_from_env(store)
    for (e, v, s, i), calls in plan_grid(points, envs, variants, seeds, store).items():
        unique = {c.key: c for c in plan_calls(calls)}  # a call reached twice (L's split) is listed once
        out.append(PlannedRun(e, v, s, points[i].suffix, [(c, call_state(c, store, remote)) for c in unique.values()]))
    return out


def forced_keys(plans: dict, stages: tuple[str, ...], scope: dict, downstream: bool) -> set[str]:
    """Keys to recompute: the named stages of the runs in scope, plus (downstream) what reads them."""
    keys: set[str] = set()
    for (env, variant, seed, _), calls in plans.items():
        if any(scope.get(k) not in (None, v) for k, v in (("env", env), ("variant", variant), ("seed", seed))):
            continue
        keys |= {k for s in stages for k in calls_of(calls, s)}
    if downstream and keys:
        changed = True
        while changed:
            changed = False
            for calls in plans.values():
                for c in plan_calls(calls):
                    if c.key not in keys and any(i.key in keys for _, i in c.inputs):
                        keys.add(c.key)
                        changed = True
    return keys
