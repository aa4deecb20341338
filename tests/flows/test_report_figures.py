"""The report's curves: epochs on whole-number ticks, and "± std over seeds" (and its band) only where
more than one seed makes a spread. Built from RunRecords alone (no MLflow)."""

from __future__ import annotations

import numpy as np

from flows import report_figures
from flows.records import RunRecord


def _rec(seed: int, variant: str = "b1") -> RunRecord:
    epochs = np.array([1, 2, 3])
    return RunRecord("hopper", variant, seed, f"run-{seed}", epochs, epochs * 10.0 + seed, epochs * 300.0,
                     final_window=2, push_up=(epochs, epochs * 2.0))


def _drawn(recs, kind, tmp_path, monkeypatch) -> dict:
    import matplotlib.pyplot as plt

    seen = {}
    close = plt.close

    def keep(fig):
        ax = fig.axes[0]
        seen.update(title=ax.get_title(), ticks=list(ax.get_xticks()), bands=len(ax.collections))
        close(fig)

    monkeypatch.setattr(plt, "close", keep)
    path = tmp_path / f"{kind}.png"
    report_figures.plot_env(recs, "hopper", kind, path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return seen


def test_one_seed_draws_no_spread_and_whole_epochs(tmp_path, monkeypatch):
    for kind in ("curves", "q"):
        seen = _drawn([_rec(0), _rec(0, "v3")], kind, tmp_path, monkeypatch)
        assert "std" not in seen["title"] and seen["bands"] == 0, seen
        assert seen["ticks"] and all(float(t).is_integer() for t in seen["ticks"]), seen["ticks"]


def test_several_seeds_draw_their_spread(tmp_path, monkeypatch):
    seen = _drawn([_rec(0), _rec(1)], "curves", tmp_path, monkeypatch)
    assert seen["title"] == "hopper: evaluation during training (smoothed, ± std over seeds)" and seen["bands"] == 1
    seen = _drawn([_rec(0), _rec(1)], "q", tmp_path, monkeypatch)
    assert seen["title"] == "hopper: Q at the push-up pairs (± std over seeds)"
