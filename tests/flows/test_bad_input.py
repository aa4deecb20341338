"""The bad-input catalogue: every mistake a user makes once fails before compute with one line on
stderr, exit code 2, and nothing written to COMBOU_HOME."""

import socket
from pathlib import Path

import pytest
import torch

from flows.cli import main


def _all_files(d: Path) -> list[Path]:
    return sorted(p for p in d.rglob("*")) if d.exists() else []


CASES = [
    ("unknown-variant", ["grid", "--variants", "v9"], "unknown variant 'v9'"),
    ("unknown-env", ["run", "--env", "cheetah", "--variant", "b1"], "unknown env 'cheetah'"),
    ("unknown-profile", ["grid", "--profile", "huge"], "unknown profile 'huge'"),
    ("negative-weight", ["grid", "--set", "combo.cql_weight=-1"], "ComboConfig.cql_weight: must be >= 0"),
    ("unknown-key", ["grid", "--set", "combo.cql_wieght=1"], "unknown key 'cql_wieght'"),
    ("not-a-section", ["grid", "--set", "combo.epochs.x=1"], "'epochs' is not a config section"),
    ("set-without-value", ["grid", "--set", "combo.cql_weight"], "expected KEY=VALUE"),
    ("not-a-number", ["grid", "--set", "combo.temperature=warm"], "ComboConfig.temperature: must be a number, got 'warm'"),
    ("not-an-integer", ["grid", "--set", "combo.epochs=2.5"], "combo.epochs: expected an integer, got 2.5"),
    ("not-a-bool", ["grid", "--set", "combo.sac.deterministic_backup=1"], "expected true or false"),
    ("fraction-out-of-range", ["grid", "--set", "dynamics.labeled_fraction=1.5"], "labeled_fraction: must be in (0, 1)"),
    ("gamma-out-of-range", ["grid", "--set", "combo.sac.gamma=1.5"], "SACConfig.gamma: must be in [0, 1]"),
    ("unknown-rollout-reward", ["grid", "--set", "combo.rollout.reward=mode"],
     "RolloutConfig.reward: must be one of ['sample', 'elite_mean'], got 'mode'"),
    ("elites-above-members", ["grid", "--set", "dynamics.elites=9"], "elites: must be <= ensemble_size"),
    ("decay-per-layer", ["grid", "--set", "dynamics.hidden=[64]"], "weight_decay: needs 2 values"),
    ("zero-size", ["grid", "--set", "data.n_labeled=0"], "DataConfig.n_labeled: must be > 0"),
    ("zero-threads", ["grid", "--set", "run.threads=0"], "RunSettings.threads: must be > 0"),
    ("bad-device", ["grid", "--set", "run.device=tpu"], "RunSettings.device: must be 'cpu' or 'cuda[:N]'"),
    ("unknown-dataset", ["grid", "--set", "data.labeled_source=deadbeef"],
     "data.labeled_source 'deadbeef': not a generated source (expert, random, medium, medium-replay, medium-expert) "
     "and no dataset artifact matches 'deadbeef'"),
    ("negative-seed", ["grid", "--seeds", "-1"], "seeds must be >= 0"),
    ("schedule-below-epochs", ["grid", "--set", "combo.epochs=10", "--set", "combo.schedule_epochs=5"],
     "ComboConfig.schedule_epochs: must be an integer >= epochs (10)"),
    ("unknown-conservative-form", ["grid", "--set", "combo.conservative_form=pairs"],
     "ComboConfig.conservative_form: must be one of ['full', 'triplets'], got 'pairs'"),
    ("report-at-epoch-zero", ["report", "--at-epochs", "100", "0"], "--at-epochs: epochs must be >= 1"),
    ("import-not-a-folder", ["import", "/nonexistent/export"], "combou import /nonexistent/export: not a folder"),
    ("export-bad-run", ["export", "hopper-b1-0", "/tmp/never-written"], "expected ENV/VARIANT/SEED"),
    ("missing-config-file", ["grid", "--config", "/nonexistent/c.toml"], "config file /nonexistent/c.toml does not exist"),
    ("zero-workers", ["grid", "--workers", "0"], "--workers must be >= 1"),
    ("unknown-matmul-precision", ["grid", "--set", "run.matmul_precision=fp16"],
     "RunSettings.matmul_precision: must be one of ['highest', 'bf16', 'auto'], got 'fp16'"),
    ("expert-matmul-precision", ["expert", "train", "--env", "hopper", "--steps", "10", "--matmul-precision", "medium"],
     "--matmul-precision: must be one of ['highest', 'bf16', 'auto'], got 'medium'"),
    ("unknown-runner", ["grid", "--runner", "slurm"], "unknown runner 'slurm'"),
    ("stage-without-force", ["stage", "train_dynamics", "--env", "hopper"], "add --force"),
    ("report-without-grid", ["report", "--name", "nothing"], "no MLflow store"),
    ("report-include-at-unknown-key", ["report", "--include-at", "data.n_labled=10000", "results/study"],
     "--include-at data.n_labled: unknown key 'n_labled'"),
    ("report-include-at-not-a-point", ["report", "--include-at", "results/study", "data.n_labeled=10000"],
     "--include-at 'results/study': expected KEY=VALUE"),
    ("ui-port-out-of-range", ["ui", "--port", "99999"], "--port 99999: must be in 1-65535"),
    ("ui-host-not-an-address", ["ui", "--host", "nohost.invalid"], "--host nohost.invalid: not an address"),
    ("env-override-bad", ["grid", "--set", 'env_overrides={"hopper": {"combo.epochs": -3}}'], "ComboConfig.epochs: must be > 0"),
    ("sweep-unknown-key", ["grid", "--sweep", "data.n_labled=1000,10000"], "--sweep data.n_labled: unknown key 'n_labled'"),
    ("sweep-bad-value", ["grid", "--sweep", "data.n_labeled=1000,lots"], "--sweep data.n_labeled=lots: DataConfig.n_labeled"),
    ("sweep-negative-value", ["grid", "--sweep", "combo.cql_weight=1,-5"], "--sweep combo.cql_weight=-5.0: ComboConfig.cql_weight: must be >= 0"),
    ("sweep-repeated-value", ["grid", "--sweep", "combo.cql_weight=1,1.0"], "value 1.0 given twice"),
    ("sweep-speed-setting", ["grid", "--sweep", "run.threads=1,2"], "--sweep run.threads: it changes speed"),
    ("zero-batch-seeds", ["grid", "--set", "run.batch_seeds=0"],
     "RunSettings.batch_seeds: must be an integer >= 1 or null, got 0"),
    ("sweep-batch-seeds", ["grid", "--sweep", "run.batch_seeds=1,3"], "--sweep run.batch_seeds: it changes speed"),
    ("sweep-unknown-dataset", ["grid", "--sweep", "data.unlabeled_source=random,deadbeef"],
     "sweep point unlabeled_source=deadbeef: data.unlabeled_source 'deadbeef': not a generated source"),
    ("sweep-replay-too-small", ["grid", "--sweep", "data.unlabeled_source=random,medium-replay", "--set",
                                "data.n_unlabeled=50000000"], "sweep point unlabeled_source=medium-replay: data.unlabeled_source "
                                "medium-replay with data.n_unlabeled 50000000: medium-replay for Hopper-v5 holds 62000"),
    ("dry-run-replay-too-small", ["grid", "--dry-run", "--set", "data.unlabeled_source=medium-replay", "--set",
                                  "data.n_unlabeled=50000000"], "medium-replay for Hopper-v5 holds 62000"),
]


@pytest.fixture
def empty_home(tmp_path, monkeypatch):
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("COMBOU_HOME", str(home))
    return home


def _check(argv, message, home, capsys):
    assert main(argv + (["--quiet"] if argv[0] in ("grid", "run", "stage") else [])) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    assert message in err, err
    assert _all_files(home) == []


@pytest.mark.parametrize("argv, message", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_fails_fast_and_writes_nothing(argv, message, empty_home, capsys):
    _check(argv, message, empty_home, capsys)


def test_ui_on_a_port_in_use(empty_home, capsys):
    with socket.socket() as held:  # another server's port: refused before the MLflow server starts
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        _check(["ui", "--port", str(port)], f"port {port} on 127.0.0.1 is in use", empty_home, capsys)


def test_unparsable_config_file(empty_home, tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[combo\ncql_weight = ")
    _check(["grid", "--config", str(bad)], f"config file {bad}: cannot parse", empty_home, capsys)


def test_unknown_key_in_config_file(empty_home, tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("combo:\n  cql_wieght: 2\n")
    _check(["grid", "--config", str(bad)], "unknown key 'combo.cql_wieght'", empty_home, capsys)


def test_bad_sweep_table_in_config_file(empty_home, tmp_path, capsys):
    bad = tmp_path / "sweep.toml"
    bad.write_text('[sweep]\n"data.n_labeled" = 1000\n')
    _check(["grid", "--config", str(bad)], "[sweep] data.n_labeled must be a non-empty list of values, got 1000",
           empty_home, capsys)
    bad.write_text('[sweep.combo]\ncql_weight = [1.0, "high"]\n')
    _check(["grid", "--config", str(bad)], "--sweep combo.cql_weight=high: ComboConfig.cql_weight", empty_home, capsys)


def test_sweep_table_outside_a_grid(empty_home, tmp_path, capsys):
    f = tmp_path / "sweep.toml"
    f.write_text('[sweep]\n"data.n_labeled" = [1000, 10000]\n')
    _check(["run", "--env", "hopper", "--variant", "b1", "--config", str(f)],
           "has a [sweep] table: sweeps run with `combou grid`", empty_home, capsys)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_a_gpu(empty_home, capsys):
    _check(["grid", "--set", "run.device=cuda"], "torch sees no CUDA device", empty_home, capsys)


def test_home_that_is_a_file(tmp_path, monkeypatch, capsys):
    f = tmp_path / "file"
    f.write_text("")
    monkeypatch.setenv("COMBOU_HOME", str(f / "home"))
    assert main(["grid", "--quiet"]) == 2
    assert "is not a directory" in capsys.readouterr().err
    assert f.read_text() == ""


def test_dataset_smaller_than_asked(empty_home, capsys):
    from pipeline.dataset import save_dataset_artifact
    from pipeline.generate import generate_random
    from pipeline.store import ArtifactStore

    ds = generate_random("hopper", 300, seed=0, progress=False)
    key = save_dataset_artifact(ArtifactStore(empty_home), ds, {"env": "Hopper-v5", "kind": "random", "n": 300, "seed": 0})
    before = _all_files(empty_home)
    assert main(["grid", "--quiet", "--set", f"data.unlabeled_source={key}"]) == 2
    err = capsys.readouterr().err
    assert f"dataset {key} has 300 transitions, 20000 asked" in err
    assert _all_files(empty_home) == before
