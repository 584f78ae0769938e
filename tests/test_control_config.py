"""ControlConfig (lgssm_ppl/control/config.py): every key reachable as key=value, bad values
refused at construction naming the key and the rule, the control recipes of the built-in tasks,
and the settings resolved for a task instance."""
import dataclasses
import subprocess
import sys
import typing

import numpy as np
import pytest

from lgssm_ppl.cli import main
from lgssm_ppl.config import recipe_names
from lgssm_ppl.control.config import (CatchConfig, ControlConfig, ViewConfig, control_keys,
                                      control_recipe, key_help)
from lgssm_ppl.control.planner.config import MPCConfig
from lgssm_ppl.plugins import TASKS

# the value each key is set to (text, as on the command line), where its type alone does not
# give one the config accepts
_SPECIAL = {"cost": ("latent", "latent"), "planner.backend": ("cvxpy", "cvxpy"),
            "catch.planner.backend": ("cvxpy", "cvxpy"),
            "planner.rank": ("closest", "closest"), "catch.planner.rank": ("closest", "closest"),
            "planner.switch_periods": ("8,12", (8, 12)),
            "catch.planner.switch_periods": ("8,12", (8, 12)),
            "planner.initial_plans": ("4", 4), "catch.planner.initial_plans": ("4", 4),
            "planner.u_min": ("-0.5", -0.5), "catch.planner.u_min": ("-0.5", -0.5),
            "planner.u_max": ("0.5", 0.5), "catch.planner.u_max": ("0.5", 0.5)}


def _value(key, tp, default):
    """A valid value for ``key`` other than ``default``, as ``(text, parsed)``."""
    if key in _SPECIAL:
        return _SPECIAL[key]
    args = [a for a in typing.get_args(tp) if a is not type(None)] or [tp]
    if args[0] is bool:
        return ("false", False) if default else ("true", True)
    if args[0] is int:
        v = 5 if default is None else default + 2
        return str(v), v
    if args[0] is float:
        v = 3.5 if default is None else 2 * default + 1.0
        return repr(v), v
    raise AssertionError(f"no test value for {key} ({tp})")


def _get(config, key):
    for part in key.split("."):
        config = getattr(config, part)
    return config


@pytest.mark.parametrize("key", list(control_keys()))
def test_every_key_is_reachable_as_key_value(key):
    """Each leaf of ControlConfig is set by ``key=value`` (parsed as its type) and leaves the
    others as they were; each has a line of help."""
    base = ControlConfig()
    text, want = _value(key, control_keys()[key], _get(base, key))
    extra = ["catch.enter=1.0", "catch.leave=2.0"] if key == "catch.enabled" else []
    config = base.override([f"{key}={text}", *extra])
    assert _get(config, key) == want
    others = {k for k in control_keys() if k != key and k not in ("catch.enter", "catch.leave")}
    assert all(_get(config, k) == _get(base, k) for k in others)
    assert key_help(key)


def test_the_keys_are_the_nested_configs_fields():
    keys = control_keys()
    mpc = [f.name for f in dataclasses.fields(MPCConfig)]
    assert [k for k in keys if k.startswith("planner.")] == [f"planner.{n}" for n in mpc]
    assert [k for k in keys if k.startswith("catch.planner.")] == [f"catch.planner.{n}"
                                                                    for n in mpc]
    assert {k for k in keys if k.startswith("views.")} == {
        f"views.{f.name}" for f in dataclasses.fields(ViewConfig)}
    assert {"cost", "history", "goal_frames", "filter_window", "catch.enabled", "catch.enter",
            "catch.leave", "catch.filter_window"} <= set(keys)


@pytest.mark.parametrize("recipe, overrides, message", [
    ("ur10", ["planner.horizon=0"], "planner.horizon must be an integer >= 1, got 0"),
    ("ur10", ["catch.planner.horizon=0"], "catch.planner.horizon must be an integer >= 1"),
    ("ur10", ["planner.horizon=x"], "planner.horizon expects an int, got 'x'"),
    ("ur10", ["planner.initial_plans=7"], "planner.initial_plans must be an integer in [1, 6]"),
    ("ur10", ["planner.backend=gurobi"], "planner.backend must be one of"),
    ("ur10", ["planner.tol=-1"], "planner.tol must be a positive number"),
    ("ur10", ["cost=pixels"], "cost: expected one of latent, measurement"),
    ("ur10", ["history=0"], "history: expected none (the task's lead-in + 1) or an integer >= 1"),
    ("ur10", ["goal_frames=0"], "goal_frames: expected an integer >= 1"),
    ("ur10", ["filter_window=0"], "filter_window: expected none (every frame) or an integer"),
    ("ur10", ["views.window=0"], "views.window: expected an integer >= 1"),
    ("ur10", ["views.lookahead=-1"], "views.lookahead: expected an integer >= 0"),
    ("ur10", ["views.manifold_ratio=-1"], "views.manifold_ratio: expected a finite number >= 0"),
    ("ur10", ["views.manifold_floor=nan"], "views.manifold_floor: expected a finite number"),
    ("ur10", ["views.manifold_horizon=0"], "views.manifold_horizon: expected an integer >= 1"),
    ("ur10", ["views.mirror=maybe"], "views.mirror expects a bool"),
    ("ur10", ["catch.enter=-1"], "catch.enter: expected a positive number"),
    ("ur10", ["catch.enabled=true"], "catch.enter: expected a positive number"),
    ("ur10", ["catch.filter_window=0"], "catch.filter_window: expected none or an integer >= 1"),
    ("ur10", ["catch.planner.Q_mpc=1,2"], "catch.planner.Q_mpc: expected a scalar"),
    ("ur10", ["plannr.horizon=3"], "unknown config key 'plannr.horizon'. Did you mean"),
    ("ur10", ["horizon"], "is not of the form key=value"),
    ("pendulum_swingup", ["catch.leave=5"], "catch.leave: expected a distance >= catch.enter"),
    ("pendulum_swingup", ["planner.Q_mpc=1,2"], "planner.Q_mpc: expected a scalar with cost=image"),
    ("pendulum_balance", ["planner.u_max=0.5"], "planner.u_max: expected bounds symmetric"),
])
def test_a_bad_value_is_refused_naming_the_key_and_the_rule(recipe, overrides, message):
    with pytest.raises(ValueError) as err:
        control_recipe(recipe).override(overrides)
    assert message in str(err.value)


def test_a_bad_value_is_refused_at_construction():
    for make, message in ((lambda: ViewConfig(window=2.5), "views.window: expected an integer"),
                          (lambda: ControlConfig(planner={"horizon": 3}), "planner: expected an"),
                          (lambda: ControlConfig(history=True), "history: expected none"),
                          (lambda: CatchConfig(enabled=1), "catch.enabled: expected true or"),
                          (lambda: MPCConfig(u_max="wide"), "MPCConfig.u_max must be a number")):
        with pytest.raises(ValueError, match=message.replace("(", "\\(")):
            make()


def test_the_recipes_of_the_built_in_tasks():
    """Every registered task loads a ControlConfig (the paper's settings where it has no
    recipe); the recipes hold the settings each task's controller uses."""
    names = TASKS.names()
    assert {"pendulum", "pendulum_balance", "pendulum_swingup", "ur10"} <= set(names)
    for name in names:
        assert isinstance(control_recipe(name), ControlConfig), name
    assert control_recipe("ur10") == ControlConfig()
    assert control_recipe("a_task_without_a_recipe") == ControlConfig()
    pendulum = control_recipe("pendulum")
    assert (pendulum.planner.horizon, pendulum.planner.R_mpc, pendulum.planner.initial_plans) == \
        (15, 0.01, 6)
    assert not pendulum.views.mirror and not pendulum.catch.enabled
    balance = control_recipe("pendulum_balance")
    assert balance == dataclasses.replace(pendulum, views=ViewConfig(mirror=True))
    swing = control_recipe("pendulum_swingup")
    assert swing.cost == "image" and swing.filter_window == 16
    assert (swing.planner.horizon, swing.planner.switch_periods, swing.planner.score_stride) == \
        (60, (16, 20, 24, 28), 3)
    assert (swing.catch.enabled, swing.catch.enter, swing.catch.leave,
            swing.catch.filter_window) == (True, 7.2, 26.0, 4)
    assert swing.catch.planner == pendulum.planner  # the balance planner catches
    # the control recipes are not training recipes
    assert "control" not in recipe_names()


def test_settings_resolved_for_a_task_take_its_bounds_and_lead_in():
    """inf bounds become the task's (the catch's the main planner's), set ones stay; history
    None becomes the task's lead-in + 1."""
    strong = TASKS.create("pendulum_balance", image_size=16, lead_in=5, torque_limit=2)
    try:
        c = control_recipe("pendulum_balance").for_task(strong)
        assert (c.planner.u_min, c.planner.u_max, c.history) == ((-2.0,), (2.0,), 6)
        assert (c.catch.planner.u_min, c.catch.planner.u_max) == ((-2.0,), (2.0,))
        narrow = control_recipe("pendulum_balance").override(
            ["planner.u_min=-0.5", "planner.u_max=0.5", "history=2"]).for_task(strong)
        assert (narrow.planner.u_min, narrow.planner.u_max, narrow.history) == (-0.5, 0.5, 2)
        assert (narrow.catch.planner.u_min, narrow.catch.planner.u_max) == (-0.5, 0.5)
        assert narrow.for_task(strong) == narrow  # resolving twice changes nothing
    finally:
        strong.close()


def test_control_help_lists_every_key_and_every_task(capsys):
    with pytest.raises(SystemExit):
        main(["control", "--help"])
    out = capsys.readouterr().out
    for key in control_keys():
        assert f"  {key} (" in out, key
    assert ", ".join(TASKS.names()) in " ".join(out.split())
    for gone in ("--horizon", "--u-max", "--offset-free", "--damped", "--mirror", "--catch"):
        assert gone not in out


def test_control_help_imports_no_torch():
    code = ("import sys\nfrom lgssm_ppl.cli import main\ntry:\n    main(['control', '--help'])\n"
            "except SystemExit:\n    pass\nprint('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.splitlines()[-1] == "False", out.stdout[-500:]


def test_bounds_wider_than_the_tasks_are_refused_when_an_episode_starts():
    """A bound set outside the task's is kept by for_task (not clipped): the policy refuses it
    at reset (tests/test_control.py), and so does a mirror policy's asymmetric pair."""
    task = TASKS.create("pendulum", image_size=16)
    try:
        c = ControlConfig().override(["planner.u_min=-5", "planner.u_max=5"]).for_task(task)
        assert (c.planner.u_min, c.planner.u_max) == (-5.0, 5.0)
        assert np.all(np.isfinite([c.catch.planner.u_min, c.catch.planner.u_max]))
    finally:
        task.close()
