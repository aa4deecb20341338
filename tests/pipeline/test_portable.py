"""`combou export` / `combou import`: a run's state moved to a store on another machine, checked file by
file before anything is written; a resumed run refills the model buffer the export left out."""

import json
from pathlib import Path

import pytest
import torch

from combou_core.variants import VARIANTS
from flows.cli import main
from pipeline.config import load_config
from pipeline.portable import EXPORT_FILE, export_runs, import_export
from pipeline.plan import plan_run
from pipeline.runner import run_plan
from pipeline.stages import StageContext
from pipeline.store import ArtifactStore

BASE = ("combo.checkpoint_every=1", "combo.steps_per_epoch=40", "combo.schedule_epochs=4", "combo.eval_every=1")


def _calls(home: Path, epochs: int):
    store = ArtifactStore(home)
    return store, plan_run(load_config("smoke", overrides=BASE + (f"combo.epochs={epochs}",)), "hopper",
                           VARIANTS["b1"], 0, store)


def _history(store, call):
    return json.loads(store.get(call.stage, call.key).file("history.json").read_text())


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A finished 2-epoch b1 run (schedule 4) exported from its home."""
    home, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("export") / "state"
    store, calls = _calls(home, 2)
    run_plan([calls["evaluate"]], StageContext(store, progress=False))
    index = export_runs(store, [calls], out)
    return home, out, index


def test_export_holds_the_plan_and_a_checkpoint_without_the_model_buffer(exported):
    home, out, index = exported
    assert {a["stage"] for a in index["artifacts"]} >= {"dataset", "split", "train_dynamics", "train_reward",
                                                        "train_combo", "evaluate"}
    [ck] = index["checkpoints"]
    assert ck["stage"] == "train_combo" and ck["epoch"] == 2 and ck["finished"]
    st = torch.load(out / "scratch" / "train_combo" / ck["key"] / "checkpoint.pt", weights_only=True)
    assert st["model_buffer"] == {} and int(st["epoch"]) == 2
    local = torch.load(home / "scratch" / "train_combo" / ck["key"] / "checkpoint.pt", weights_only=True)
    assert local["model_buffer"]["ptr"] is not None  # the home's own final state keeps it
    assert json.loads((out / EXPORT_FILE).read_text())["format"] == "combou-export/1"


def test_an_imported_run_extends_in_a_new_home_refilling_its_model_buffer(exported, tmp_path):
    _, out, _ = exported
    home = tmp_path / "new"
    store, calls = _calls(home, 4)
    done = import_export(store, out)
    assert len(done["checkpoints"]) == 1 and not done["regenerate"]
    long = calls["train_combo"]
    results = run_plan([long], StageContext(store, progress=False))
    assert [r.cached for r in results if r.stage != "train_combo"] == [True] * (len(results) - 1)  # all imported
    hist = _history(store, long)
    assert [h["epoch"] for h in hist] == [1, 2, 3, 4]
    src_store, src_calls = _calls(exported[0], 2)
    assert hist[:2] == _history(src_store, src_calls["train_combo"])  # the prefix's epochs, as they were
    # a second import keeps what the store has now (the run's later final state included)
    again = import_export(store, out)
    assert again["artifacts"] == [] and again["checkpoints"] == []


def test_import_of_a_folder_that_is_not_an_export_is_one_line_and_writes_nothing(tmp_path, capsys, monkeypatch):
    home = tmp_path / "home"
    monkeypatch.setenv("COMBOU_HOME", str(home))
    (tmp_path / "notexport").mkdir()
    assert main(["import", str(tmp_path / "notexport")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not an export (no export.json" in err[0]
    assert not home.exists()


def test_import_of_a_tampered_export_names_the_file_and_writes_nothing(exported, tmp_path, capsys, monkeypatch):
    import shutil

    _, out, index = exported
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    reward = next(a for a in index["artifacts"] if a["stage"] == "train_reward")
    with open(bad / "artifacts" / "train_reward" / reward["key"] / "reward.pt", "r+b") as f:
        f.seek(100)
        f.write(b"\x00\x01\x02")
    home = tmp_path / "home"
    monkeypatch.setenv("COMBOU_HOME", str(home))
    assert main(["import", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"train_reward {reward['key']}" in err[0] and "reward.pt does not match" in err[0]
    assert not home.exists()


def test_the_export_command_writes_the_same_index_and_prints_sizes(exported, tmp_path, capsys, monkeypatch):
    home, _, index = exported
    monkeypatch.setenv("COMBOU_HOME", str(home))
    sets = [a for s in BASE + ("combo.epochs=2",) for a in ("--set", s)]
    assert main(["export", "hopper/b1/0", str(tmp_path / "cli"), "--profile", "smoke", *sets]) == 0
    out = capsys.readouterr().out
    assert "checkpoint(s)" in out and "epoch 2 (finished)" in out
    cli = json.loads((tmp_path / "cli" / EXPORT_FILE).read_text())
    assert [(a["stage"], a["key"]) for a in cli["artifacts"]] == [(a["stage"], a["key"]) for a in index["artifacts"]]
    assert main(["export", "hopper/nope/0", str(tmp_path / "x"), "--profile", "smoke"]) == 2
    assert "unknown variant 'nope'" in capsys.readouterr().err


def test_an_export_with_the_model_buffer_resumes_a_killed_run_exactly_in_a_new_home(tmp_path):
    """A run stopped at epoch 2 of 4, exported with its model buffer and resumed elsewhere, ends with
    the metrics of the run trained straight to 4 epochs."""
    straight_home, src, dst = tmp_path / "straight", tmp_path / "src", tmp_path / "dst"
    store, calls = _calls(straight_home, 4)
    run_plan([calls["train_combo"]], StageContext(store, progress=False))
    expected = _history(store, calls["train_combo"])
    # the source home: the same run, its checkpoint at epoch 2 (as a killed run leaves it)
    s_store, s_calls = _calls(src, 2)
    run_plan([s_calls["train_combo"]], StageContext(s_store, progress=False))
    _, long = _calls(src, 4)
    ck = src / "scratch" / "train_combo" / long["train_combo"].key / "checkpoint.pt"
    ck.parent.mkdir(parents=True)
    ck.write_bytes((src / "scratch" / "train_combo" / s_calls["train_combo"].key / "checkpoint.pt").read_bytes())
    index = export_runs(s_store, [long], tmp_path / "e", model_buffer=True)
    assert [c["model_buffer"] for c in index["checkpoints"] if c["key"] == long["train_combo"].key] == [True]
    d_store, d_calls = _calls(dst, 4)
    import_export(d_store, tmp_path / "e")
    run_plan([d_calls["train_combo"]], StageContext(d_store, progress=False))
    strip = lambda hs: [{k: v for k, v in h.items() if not k.startswith("time/")} for h in hs]  # noqa: E731
    assert strip(_history(d_store, d_calls["train_combo"])) == strip(expected)


def test_exports_into_one_folder_collect_their_runs(exported, tmp_path):
    """Two exports of different runs into one folder: the index lists both, and imports both."""
    import shutil

    home = shutil.copytree(exported[0], tmp_path / "home")  # this test trains there: the fixture's stays as it was
    out = tmp_path / "both"
    export_runs(ArtifactStore(home), [_calls(home, 2)[1]], out)
    store4, calls4 = _calls(home, 4)
    run_plan([calls4["train_combo"]], StageContext(store4, progress=False))  # extends the 2-epoch run
    index = export_runs(store4, [calls4], out)
    keys = {c["key"] for c in index["checkpoints"]}
    assert keys == {_calls(home, 2)[1]["train_combo"].key, calls4["train_combo"].key}
    done = import_export(ArtifactStore(tmp_path / "new"), out)
    assert {c["key"] for c in done["checkpoints"]} == keys
