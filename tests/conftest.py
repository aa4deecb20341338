"""Session-wide: the user cache (the Prefect database template) goes to a temporary directory, so
tests never read or write ~/.cache, and the session's first fresh Prefect home makes the template
that later fresh homes start from. The longest test files run first (below)."""

import os
import tempfile
from pathlib import Path

os.environ["COMBOU_CACHE_DIR"] = tempfile.mkdtemp(prefix="combou-cache-")

# `make test` hands whole files to its worker processes (pytest-xdist --dist loadfile) in collection
# order (--no-loadscope-reorder), so the longest go first: one started last would run alone at the end.
# From `make test`'s --durations on a 2-core Zen 1 (session 11): the signal chains ~650 s, the rest
# 35-150 s each; every other file takes seconds.
LONGEST_FIRST = ("flows/test_signals.py", "flows/test_topology.py", "flows/test_runners.py",
                 "flows/test_concurrency.py", "combou_core/test_learning.py", "flows/test_resume_tracking.py",
                 "flows/test_grid.py", "flows/test_baselines_grid.py", "pipeline/test_resume.py",
                 "flows/test_run_finish.py")
TESTS = Path(__file__).parent


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}

    def place(item) -> int:
        try:
            return rank.get(Path(item.path).relative_to(TESTS).as_posix(), len(rank))
        except ValueError:  # a test outside tests/
            return len(rank)

    items.sort(key=place)  # stable: within a file, and among the rest, the collected order
