"""Build the labeled set L and the unlabeled set U of an experiment from two sources.

Any source can play either role: U is its source with rewards dropped (the key is absent, never zeros),
L must come from a source that has rewards. Both are drawn independently, so when one source plays
both roles L and U may share transitions.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Optional

from pipeline.dataset import DataError, Dataset, take


def split_labeled(labeled: Dataset, n_labeled: int = 10_000, seed: int = 0, whole_episodes: bool = True) -> Dataset:
    """L alone: n_labeled transitions of `labeled`, the same rows `split_labeled_unlabeled` gives it
    (L's draw does not depend on U), for a variant that reads no U. Raises DataError if `labeled` has
    no rewards or fewer transitions than asked."""
    _check_labeled(labeled, n_labeled)
    return _take_labeled(labeled, n_labeled, seed, whole_episodes)


def split_labeled_unlabeled(labeled: Dataset, unlabeled: Dataset, n_labeled: int = 10_000,
                            n_unlabeled: int = 1_000_000, seed: int = 0,
                            whole_episodes: bool = True) -> tuple[Dataset, Dataset]:
    """(L, U): n_labeled transitions of `labeled` and n_unlabeled of `unlabeled` without rewards.

    With whole_episodes (default) each is whole episodes in a seeded random order, only the last one
    cut; otherwise the first n transitions. Raises DataError if `labeled` has no rewards, if the two
    sources are for different envs, or if a source has fewer transitions than asked."""
    _check_labeled(labeled, n_labeled, env_of_u=unlabeled.env_id)
    _check_size("unlabeled", unlabeled, n_unlabeled)
    lab = _take_labeled(labeled, n_labeled, seed, whole_episodes)
    # Distinct seeds per role, so one source in both roles is not drawn in the same order.
    unl = take(unlabeled, n_unlabeled, whole_episodes, seed + 1, what=f"unlabeled source {unlabeled.source!r}")
    unl = unl.without_rewards()
    unl.provenance = {**unl.provenance, "split": {"role": "unlabeled", "n": n_unlabeled, "seed": seed + 1,
                                                  "whole_episodes": whole_episodes}}
    return lab, unl


def _check_labeled(labeled: Dataset, n_labeled, env_of_u: Optional[str] = None) -> None:
    """L's checks, in the order its errors are reported: rewards, U's env (when there is a U), size."""
    if not labeled.has_rewards:
        raise DataError(f"labeled source {labeled.source!r} has no rewards: it can only be the unlabeled source")
    if env_of_u is not None and labeled.env_id != env_of_u:
        raise DataError(f"labeled source is for {labeled.env_id}, unlabeled source for {env_of_u}")
    _check_size("labeled", labeled, n_labeled)


def _take_labeled(labeled: Dataset, n_labeled: int, seed: int, whole_episodes: bool) -> Dataset:
    lab = take(labeled, n_labeled, whole_episodes, seed, what=f"labeled source {labeled.source!r}")
    return replace(lab, role="labeled",
                   provenance={**lab.provenance, "split": {"role": "labeled", "n": n_labeled, "seed": seed,
                                                           "whole_episodes": whole_episodes}})


def _check_size(role: str, ds: Dataset, n) -> None:
    if isinstance(n, int) and not isinstance(n, bool) and n > len(ds):
        raise DataError(f"{role} source {ds.source!r} has {len(ds)} transitions, {n} asked")
