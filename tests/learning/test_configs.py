"""The learners' configurations check their values when built (``CheckedConfig``, raising
``InvalidParameterError`` as ``PlateFitter`` does): every numeric or string field
has a range or choices, each range's edges are where they say, types are those of the annotations, and settings
too large for the task are refused before the memory is taken. The command line's side is in
tests/runs/test_train_cli.py."""

from __future__ import annotations

import dataclasses
import math
import typing

import numpy as np
import pytest

from chladni_models import learning
from chladni_models.core.errors import InvalidParameterError
from chladni_models.core.task import Task
from chladni_models.learning import Interval

TASK = Task(target_mm=np.array([[40.0, 10.0]]), tolerance_mm=2.0, plate_size_mm=(50.0, 50.0),
            start_mm=np.array([[10.0, 10.0]]))


def _fields(algo):
    cls = learning.ALGORITHMS[algo].config_class
    hints = typing.get_type_hints(cls)
    return cls, [(f.name, hints[f.name], f.default) for f in dataclasses.fields(cls)]


def _edges(algo):
    """(algo, field, value, accepted) at and just beyond every edge of every range."""
    cls, fields = _fields(algo)
    for name, hint, _ in fields:
        rule = cls._parameter_constraints.get(name)
        if not isinstance(rule, Interval):
            continue
        integer = hint is int or typing.get_args(hint) == (int, ...)
        step = 1 if integer else 1e-6
        for edge, outward, closed in ((rule.low, -step, rule.closed in ("both", "left")),
                                      (rule.high, step, rule.closed in ("both", "right"))):
            if edge is None:
                continue
            value = int(edge) if integer else float(edge)
            inside = value if closed else value - outward
            yield algo, name, inside, True
            yield algo, name, value + outward if closed else value, False


EDGES = [case for algo in learning.ALGORITHMS for case in _edges(algo)]


@pytest.mark.parametrize("algo", list(learning.ALGORITHMS))
def test_every_numeric_or_string_field_has_a_range_or_choices(algo):
    cls, fields = _fields(algo)
    unruled = [name for name, hint, _ in fields if hint is not bool and name not in cls._parameter_constraints]
    assert not unruled
    assert set(cls._parameter_constraints) <= {name for name, _, _ in fields}   # no rule of a field gone
    cls()                                                                        # the defaults are in range


@pytest.mark.parametrize(("algo", "name", "value", "accepted"), EDGES,
                         ids=[f"{a}-{n}-{v}-{'in' if ok else 'out'}" for a, n, v, ok in EDGES])
def test_a_range_accepts_its_edges_and_refuses_beyond_them(algo, name, value, accepted):
    cls, fields = _fields(algo)
    hint = dict((n, h) for n, h, _ in fields)[name]
    if typing.get_origin(hint) is tuple:
        value = (value,)
    if accepted:
        assert getattr(cls(**{name: value}), name) == value
    else:
        with pytest.raises(InvalidParameterError, match=rf"^{name} must be "):
            cls(**{name: value})


@pytest.mark.parametrize(("algo", "settings", "message"), [
    ("plan", {"epsilon": True}, "epsilon must be a number, got true"),
    ("plan", {"plan_every": 2.0}, "plan_every must be an integer, got 2.0"),
    ("nfq", {"explore_untried": 1}, "explore_untried must be true or false, got 1"),
    ("plan", {"combine": "mean"}, 'combine must be one of "summed", "squared", got "mean"'),
    ("plan", {"loss_plays": math.nan}, "loss_plays must be finite, got NaN"),
    ("plan", {"max_value_plays": math.inf}, "max_value_plays must be finite, got Infinity"),
    ("nfq", {"objective": 3}, "objective must be a string, got 3"),
    ("nfq", {"objective": "distance"}, 'objective must be one of "progress", "squared_distance", "auto"'),
    ("nfq-mlp", {"hidden": [64, 0]}, "hidden must be a list of entries in [1, 4096], got [64, 0]"),
    ("nfq-mlp", {"hidden": [64, "a"]}, 'hidden must be a list of ints, got [64, "a"]'),
    ("nfq-paper", {"validation_fraction": 1}, "validation_fraction must be in [0, 1), got 1"),
])
def test_a_wrong_type_or_choice_is_refused_by_name(algo, settings, message):
    with pytest.raises(InvalidParameterError) as info:
        learning.config_from_dict(algo, settings)
    assert str(info.value).startswith(message)


def test_an_int_is_a_float_setting_and_keeps_its_value():
    assert learning.config_from_dict("plan", {"rbf_margin_mm": 12}).rbf_margin_mm == 12


def test_a_lattice_too_fine_for_memory_is_refused_before_it_is_built():
    with pytest.raises(InvalidParameterError, match=r"lattice_mm 0.01 over the 46 x 16 mm box gives 7,366,201 "
                                                    r"lattice nodes"):
        learning.make_learner(TASK, 52, learning.PlanConfig(lattice_mm=0.01), seed=0)
    learning.make_learner(TASK, 52, learning.PlanConfig(lattice_mm=0.25), seed=0)   # 185 x 65 nodes: fine


@pytest.mark.parametrize("algo", ["nfq", "plan"])
def test_an_rbf_network_too_large_for_memory_is_refused_before_it_is_built(algo):
    config = learning.config_from_dict(algo, {"rbf_spacing_mm": 0.3})
    with pytest.raises(InvalidParameterError, match=r"rbf_spacing_mm 0.3 over the 46 x 16 mm box gives 8,316 "
                                                    r"features per note, whose 52 inverses would need 28.8 GB"):
        learning.make_learner(TASK, 52, config, seed=0)
    finer = learning.config_from_dict(algo, {"rbf_spacing_mm": 1.5})   # 31 x 11 units: 48 MB of inverses
    assert learning.make_learner(TASK, 52, finer, seed=0) is not None
