"""A report's runs read at milestones: the final and best up to each epoch, computed as a run's own
are at its end; a run short of a milestone has no number there."""

import numpy as np

from flows.milestones import at_epoch, milestones_markdown, running_final, write_milestones
from flows.report import RunRecord


def _rec(variant, seed, last_epoch, final_window=3):
    epochs = np.arange(2, last_epoch + 1, 2)  # evaluated every 2 epochs
    return RunRecord("walker2d", variant, seed, f"r{variant}{seed}", epochs, epochs.astype(float), epochs * 10.0,
                     final_window)


def test_a_run_is_read_at_an_epoch_from_its_evaluations_up_to_it():
    r = _rec("b1", 0, 20)
    assert at_epoch(r, 10) == (np.mean([6.0, 8.0, 10.0]), 10.0)  # the last 3 evaluations up to epoch 10
    assert at_epoch(r, 20) == (np.mean([16.0, 18.0, 20.0]), 20.0)
    assert at_epoch(r, 21) is None  # not reached
    e, f = running_final(r)
    assert e[-1] == 20 and f[-1] == at_epoch(r, 20)[0] and f[0] == 2.0


def test_the_milestone_table_names_where_a_short_run_is_and_averages_the_rest(tmp_path):
    recs = [_rec("b1", 0, 20), _rec("b1", 1, 12), _rec("v1", 0, 20)]
    md = milestones_markdown(recs, [10, 20], {("walker2d", "b1"): (82.4, 10.2)})
    at10 = md.split("### walker2d at epoch 20")[0]
    assert "| b1 | 8.0 / 10.0 | 8.0 / 10.0 | 8.0 ± 0.0 | 82.4 ± 10.2 |" in at10
    assert "| v1 | 8.0 / 10.0 |  | 8.0 |  |" in at10  # one seed: no spread shown
    at20 = md.split("### walker2d at epoch 20")[1]
    assert "| b1 | 18.0 / 20.0 | (at epoch 12) | 18.0 | 82.4 ± 10.2 |" in at20
    _, pngs = write_milestones(recs, [10, 20], {}, tmp_path)
    assert (tmp_path / "milestones.md").read_text().startswith("## At each budget")
    assert [p.name for p in pngs] == ["budget_walker2d.png"] and pngs[0].stat().st_size > 1000
