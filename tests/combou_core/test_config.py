"""Config validation and the dict round trip."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json

import pytest

from combou_core import config as config_module
from combou_core.config import (ComboConfig, ConfigError, EnsembleConfig, OnlineSACConfig, RolloutConfig,
                                SACConfig)
from combou_core.errors import CombouError

ALL = (SACConfig, EnsembleConfig, RolloutConfig, ComboConfig, OnlineSACConfig)


@pytest.mark.parametrize("cls, kwargs, field", [
    (ComboConfig, dict(cql_weight=-1), "ComboConfig.cql_weight"),
    (ComboConfig, dict(temperature=0), "ComboConfig.temperature"),
    (ComboConfig, dict(num_repeat=0), "ComboConfig.num_repeat"),
    (ComboConfig, dict(epochs=0), "ComboConfig.epochs"),
    (ComboConfig, dict(eval_episodes=-1), "ComboConfig.eval_episodes"),
    (ComboConfig, dict(max_abs_q=-5.0), "ComboConfig.max_abs_q"),
    (ComboConfig, dict(push_down_states="model"), "ComboConfig.push_down_states"),
    (EnsembleConfig, dict(elites=8, ensemble_size=7), "EnsembleConfig.elites"),
    (EnsembleConfig, dict(ensemble_size=0), "EnsembleConfig.ensemble_size"),
    (EnsembleConfig, dict(hidden=(64, 64)), "EnsembleConfig.weight_decay"),  # 5 decays for 3 layers
    (EnsembleConfig, dict(hidden=(8,), weight_decay=(1e-4, -1.0)), "EnsembleConfig.weight_decay"),
    (EnsembleConfig, dict(holdout_fraction=0.0), "EnsembleConfig.holdout_fraction"),
    (EnsembleConfig, dict(holdout_fraction=1.0), "EnsembleConfig.holdout_fraction"),
    (EnsembleConfig, dict(labeled_fraction=1.0), "EnsembleConfig.labeled_fraction"),
    (EnsembleConfig, dict(epoch_size=0), "EnsembleConfig.epoch_size"),
    (EnsembleConfig, dict(lr=0.0), "EnsembleConfig.lr"),
    (EnsembleConfig, dict(improvement=-0.1), "EnsembleConfig.improvement"),
    (SACConfig, dict(gamma=1.5), "SACConfig.gamma"),
    (SACConfig, dict(tau=-0.1), "SACConfig.tau"),
    (SACConfig, dict(actor_hidden=()), "SACConfig.actor_hidden"),
    (SACConfig, dict(critic_hidden=(64, 0)), "SACConfig.critic_hidden"),
    (SACConfig, dict(batch_size=0), "SACConfig.batch_size"),
    (SACConfig, dict(batch_size=True), "SACConfig.batch_size"),  # a bool is not a count
    (SACConfig, dict(critic_lr="fast"), "SACConfig.critic_lr"),
    (RolloutConfig, dict(horizon=0), "RolloutConfig.horizon"),
    (RolloutConfig, dict(retain=-1), "RolloutConfig.retain"),
    (OnlineSACConfig, dict(start_steps=-1), "OnlineSACConfig.start_steps"),
    (OnlineSACConfig, dict(total_steps=0), "OnlineSACConfig.total_steps"),
])
def test_bad_values_fail_at_construction_naming_the_field(cls, kwargs, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")) as e:
        cls(**kwargs)
    assert isinstance(e.value, CombouError) and isinstance(e.value, ValueError)


def test_good_edge_values_are_accepted():
    ComboConfig(cql_weight=0.0, eval_episodes=0)
    EnsembleConfig(elites=7, ensemble_size=7, labeled_fraction=None)
    OnlineSACConfig(start_steps=0)
    SACConfig(target_entropy=None, gamma=1.0)


@pytest.mark.parametrize("cls", ALL)
def test_dict_round_trip_through_json(cls):
    cfg = cls()
    d = json.loads(json.dumps(cfg.to_dict()))
    assert cls.from_dict(d) == cfg


def test_nested_round_trip_keeps_changes():
    cfg = ComboConfig(sac=SACConfig(actor_hidden=(32, 16), gamma=0.9), rollout=RolloutConfig(horizon=3),
                      cql_weight=1.5)
    d = cfg.to_dict()
    assert d["sac"]["actor_hidden"] == [32, 16] and d["rollout"]["horizon"] == 3
    back = ComboConfig.from_dict(json.loads(json.dumps(d)))
    assert back == cfg and back.sac.actor_hidden == (32, 16)
    partial = ComboConfig.from_dict({"cql_weight": 2.0, "sac": {"gamma": 0.95}})
    assert partial.cql_weight == 2.0 and partial.sac.gamma == 0.95 and partial.sac.batch_size == 256


def test_from_dict_rejects_unknown_keys_and_bad_tables():
    with pytest.raises(ConfigError, match=r"ComboConfig: unknown field\(s\) \['cql_wieght'\]"):
        ComboConfig.from_dict({"cql_wieght": 1.0})
    with pytest.raises(ConfigError, match=r"SACConfig: unknown field\(s\) \['lr'\]"):
        ComboConfig.from_dict({"sac": {"lr": 1e-3}})
    with pytest.raises(ConfigError, match=r"ComboConfig.rollout: expected a table"):
        ComboConfig.from_dict({"rollout": 5})
    with pytest.raises(ConfigError, match="ComboConfig.cql_weight"):
        ComboConfig.from_dict({"cql_weight": -2})  # validation runs on from_dict too


def test_configs_are_frozen_and_replace_validates():
    cfg = ComboConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.cql_weight = 1.0  # type: ignore[misc]
    assert cfg.replace(cql_weight=1.0).cql_weight == 1.0
    with pytest.raises(ConfigError, match="ComboConfig.cql_weight"):
        cfg.replace(cql_weight=-1.0)


def test_every_field_has_a_docstring():
    tree = ast.parse(inspect.getsource(config_module))
    classes = {node.name: node for node in tree.body if isinstance(node, ast.ClassDef)}
    for cls in ALL:
        body = classes[cls.__name__].body
        documented = {stmt.target.id for stmt, nxt in zip(body, body[1:])
                      if isinstance(stmt, ast.AnnAssign) and isinstance(nxt, ast.Expr)
                      and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)}
        missing = {f.name for f in dataclasses.fields(cls)} - documented
        assert not missing, f"{cls.__name__}: fields without a docstring: {sorted(missing)}"


def test_schedule_epochs_below_epochs_is_refused_naming_both():
    from combou_core.config import ComboConfig, ConfigError

    with pytest.raises(ConfigError, match=r"ComboConfig.schedule_epochs: must be an integer >= epochs \(100\).*got 50"):
        ComboConfig(epochs=100, schedule_epochs=50)
    assert ComboConfig(epochs=100, schedule_epochs=1000).horizon == 1000
    assert ComboConfig(epochs=100).horizon == 100


def test_fields_added_later_stay_out_of_the_dict_at_their_default():
    """Keys hash `to_dict`: schedule_epochs and conservative_form at their defaults leave it (and every
    key made before they existed) as it was, and set they enter it and round-trip."""
    from combou_core.config import ComboConfig

    plain = ComboConfig(epochs=100).to_dict()
    assert "schedule_epochs" not in plain and "conservative_form" not in plain
    assert ComboConfig.from_dict(plain) == ComboConfig(epochs=100)
    set_ = ComboConfig(epochs=100, schedule_epochs=1000, conservative_form="triplets")
    d = set_.to_dict()
    assert d["schedule_epochs"] == 1000 and d["conservative_form"] == "triplets"
    assert ComboConfig.from_dict(d) == set_
