"""Sweeps: parsing, expansion into points, validation, and which stage keys the points share."""

import pytest

from combou_core.config import ConfigError
from combou_core.variants import VARIANTS
from pipeline.config import load_config
from pipeline.plan import plan_run
from pipeline.store import ArtifactStore
from pipeline.sweep import load_sweep, split_values


@pytest.fixture
def store(tmp_path):
    return ArtifactStore(tmp_path)


def test_values_split_on_top_level_commas_only():
    assert split_values("1,2.5,medium-replay") == ["1", "2.5", "medium-replay"]
    assert split_values("[64, 64],[128,128]") == ["[64, 64]", "[128,128]"]
    assert split_values('"a,b",c') == ['"a,b"', "c"]


def test_two_axes_expand_to_their_product_in_order():
    base = load_config("smoke")
    sweep = load_sweep(sweeps=("data.n_labeled=1000,10000,100000", "combo.cql_weight=1,5"))
    pts = sweep.points(base)
    assert [p.values for p in pts] == [
        (("data.n_labeled", n), ("combo.cql_weight", w)) for n in (1000, 10000, 100000) for w in (1.0, 5.0)]
    for p in pts:
        (_, n), (_, w) = p.values
        assert p.config.data.n_labeled == n and p.config.combo.cql_weight == w
        assert p.config.combo.epochs == base.combo.epochs  # the rest of the base config is kept
    assert pts[1].suffix == "n_labeled=1000-cql_weight=5.0"
    assert pts[1].tags == {"sweep.data.n_labeled": "1000", "sweep.combo.cql_weight": "5.0"}
    assert sweep.definition() == '{"data.n_labeled":[1000,10000,100000],"combo.cql_weight":[1.0,5.0]}'
    assert len({p.identity for p in pts}) == 6


def test_an_integer_for_a_float_setting_is_the_same_experiment_as_the_float(store):
    """`cql_weight=5` and the profile's 5.0 must give one artifact key, not two."""
    base = load_config("smoke")
    (p,) = load_sweep(sweeps=("combo.cql_weight=5",)).points(base)
    assert isinstance(p.config.combo.cql_weight, float)
    a = plan_run(base, "hopper", VARIANTS["v3"], 0, store)
    b = plan_run(p.config, "hopper", VARIANTS["v3"], 0, store)
    assert {k: c.key for k, c in a.items()} == {k: c.key for k, c in b.items()}


def test_list_values_and_nested_sweep_tables(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('[sweep]\n"combo.sac.actor_hidden" = [[16, 16], [32, 32]]\n[sweep.data]\nn_labeled = [500, 900]\n')
    sweep = load_sweep(files=(str(f),))
    assert [k for k, _ in sweep.axes] == ["combo.sac.actor_hidden", "data.n_labeled"]
    pts = sweep.points(load_config("smoke", files=(str(f),), sweep_ok=True))
    assert [p.config.combo.sac.actor_hidden for p in pts[::2]] == [(16, 16), (32, 32)]
    assert pts[0].suffix == "actor_hidden=[16,16]-n_labeled=500"
    # --sweep on a key the file sweeps replaces the file's axis
    again = load_sweep(files=(str(f),), sweeps=("data.n_labeled=700",))
    assert dict(again.axes)["data.n_labeled"] == (700,)


def test_a_config_file_with_a_sweep_table_is_refused_outside_a_grid(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('[sweep]\n"data.n_labeled" = [500, 900]\n')
    with pytest.raises(ConfigError, match=r"has a \[sweep\] table: sweeps run with `combou grid`"):
        load_config("smoke", files=(str(f),))


def test_a_swept_value_wins_over_env_overrides():
    base = load_config("cpu")  # walker2d overrides combo.rollout.horizon to 1
    pts = load_sweep(sweeps=("combo.rollout.horizon=2,3",)).points(base)
    assert [p.config.for_env("walker2d").combo.rollout.horizon for p in pts] == [2, 3]
    assert base.for_env("walker2d").combo.rollout.horizon == 1


def test_a_set_value_wins_over_env_overrides_as_a_swept_one_does():
    cfg = load_config("cpu", overrides=("combo.rollout.horizon=3",))
    assert cfg.for_env("walker2d").combo.rollout.horizon == 3 and cfg.for_env("hopper").combo.rollout.horizon == 3
    # a key the env does not override leaves its other per-env settings alone
    assert load_config("cpu", overrides=("combo.cql_weight=1.0",)).for_env("walker2d").combo.rollout.horizon == 1


def test_points_are_validated_as_a_whole_not_axis_by_axis():
    base = load_config("smoke")  # dynamics: 3 members, 2 elites
    ok = load_sweep(sweeps=("dynamics.ensemble_size=5",  "dynamics.elites=4")).points(base)
    assert ok[0].config.dynamics.elites == 4  # 4 elites of 5 members: valid, though 4 > the base's 3
    with pytest.raises(ConfigError, match=r"--sweep dynamics.ensemble_size=5, dynamics.elites=6: EnsembleConfig.elites"):
        load_sweep(sweeps=("dynamics.ensemble_size=5", "dynamics.elites=4,6")).points(base)


@pytest.mark.parametrize("arg, message", [
    ("data.n_labled=1,2", "--sweep data.n_labled: unknown key 'n_labled'"),
    ("data.n_labeled=1000,abc", "--sweep data.n_labeled=abc: DataConfig.n_labeled: must be a number, got 'abc'"),
    ("data.n_labeled=2.5", "--sweep data.n_labeled=2.5: data.n_labeled: expected an integer, got 2.5"),
    ("combo.cql_weight=1,1.0", "--sweep combo.cql_weight: value 1.0 given twice"),
    ("combo.sac=1,2", "--sweep combo.sac: 'sac' is a config section, not a setting"),
    ("run.threads=1,2", "--sweep run.threads: it changes speed, not the experiment"),
    ("env_overrides.walker2d=1", "--sweep env_overrides.walker2d: not a sweepable setting"),
    ("data.n_labeled", "--sweep 'data.n_labeled': expected KEY=V1,V2,..."),
    ("data.n_labeled=1000,", "an empty value"),
])
def test_bad_sweeps_name_the_key_or_value(arg, message):
    with pytest.raises(ConfigError) as e:
        load_sweep(sweeps=(arg,)).points(load_config("smoke"))
    assert message in str(e.value) and "\n" not in str(e.value)


def _keys(cfg, store, env="hopper", variant="v3", seed=0):
    return {k: c.key for k, c in plan_run(cfg, env, VARIANTS[variant], seed, store).items()}


def test_a_cql_weight_sweep_shares_data_and_models(store):
    pts = load_sweep(sweeps=("combo.cql_weight=0.5,1,5",)).points(load_config("study"))
    keys = [_keys(p.config, store) for p in pts]
    for shared in ("dataset", "split", "train_dynamics", "train_reward", "label_unlabeled"):
        assert len({k[shared] for k in keys}) == 1, shared
    assert len({k["train_combo"] for k in keys}) == len({k["evaluate"] for k in keys}) == 3


def test_an_n_labeled_sweep_shares_the_unlabeled_data(store):
    base = load_config("study")
    pts = load_sweep(sweeps=("data.n_labeled=1000,10000,100000",)).points(base)
    plans = [plan_run(p.config, "hopper", VARIANTS["v3"], 0, store) for p in pts]
    unlabeled = {dict(pl["split"].inputs)["unlabeled"].key for pl in plans}
    labeled = {dict(pl["split"].inputs)["labeled"].key for pl in plans}
    assert len(unlabeled) == 1 and len(labeled) == 3
    # the 10k point is the main grid's run: every key equal to the unswept study config's
    assert _keys(pts[1].config, store) == _keys(base, store)


def test_a_yaml_config_file_holds_a_sweep_too(tmp_path):
    f = tmp_path / "s.yaml"
    f.write_text("combo:\n  epochs: 2\nsweep:\n  combo.cql_weight: [0.5, 5]\n  data:\n    n_labeled: [500]\n")
    base = load_config("smoke", files=(str(f),), sweep_ok=True)
    pts = load_sweep(files=(str(f),)).points(base)
    assert [(p.config.combo.cql_weight, p.config.data.n_labeled, p.config.combo.epochs) for p in pts] == [
        (0.5, 500, 2), (5.0, 500, 2)]
