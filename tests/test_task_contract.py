"""The task contract (``lgssm_ppl.tasks.base``): every built-in task declares it, a task that
leaves a declaration out or gets one wrong is refused by name, and the library itself keeps no
table or branch keyed by a built-in task's name (so a plugin is served as the built-ins are)."""
from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from lgssm_ppl.plugins import TASKS
from lgssm_ppl.tasks.base import (ControlReport, Coordinate, ProbeSpec, Task,
                                  logged_coordinates)

PACKAGE = Path(__file__).resolve().parents[1] / "lgssm_ppl"
BUILT_IN = ("pendulum", "pendulum_balance", "pendulum_swingup", "ur10")


def _name_keyed(tree: ast.AST) -> list[tuple[int, str]]:
    """``(line, what)`` of every dict keyed by a built-in task's name (a literal, or ``dict()``
    keywords), every comparison with one, and every ``.startswith`` of one."""

    def named(node) -> bool:
        return isinstance(node, ast.Constant) and node.value in BUILT_IN

    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict) and any(named(k) for k in node.keys if k is not None):
            found.append((node.lineno, "a dict keyed by task names"))
        elif isinstance(node, ast.Call):
            func = node.func
            if isinstance(func, ast.Name) and func.id == "dict" and any(
                    k.arg in BUILT_IN for k in node.keywords):
                found.append((node.lineno, "dict() keyed by task names"))
            if isinstance(func, ast.Attribute) and func.attr in ("startswith", "endswith") \
                    and any(named(a) for a in node.args):
                found.append((node.lineno, f".{func.attr}() of a task name"))
        elif isinstance(node, ast.Compare) and any(named(c) for c in [node.left, *node.comparators]):
            found.append((node.lineno, "a comparison with a task name"))
        elif isinstance(node, ast.Compare) and any(
                isinstance(c, (ast.Tuple, ast.List, ast.Set)) and any(named(e) for e in c.elts)
                for c in node.comparators):
            found.append((node.lineno, "a membership test in task names"))
    return found


def test_the_library_keys_nothing_by_a_built_in_task_name():
    """What evaluation and control read of a task comes from its declarations: a dict keyed by
    "pendulum" or "ur10", or a branch on those names, anywhere in lgssm_ppl/ would serve the
    built-ins and fail a plugin."""
    offences = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for line, what in _name_keyed(ast.parse(path.read_text(), str(path))):
            offences.append(f"{path.relative_to(PACKAGE.parent)}:{line}: {what}")
    assert not offences, "declare it on the task instead (lgssm_ppl.tasks.base.Task):\n" + \
        "\n".join(offences)


def test_the_scan_finds_what_it_forbids():
    """The scan above is only as good as its detector: each forbidden form is found."""
    source = ('PROBE = {"pendulum": 1}\nT = dict(ur10=0.05)\nif task == "ur10": pass\n'
              'x = name.startswith("pendulum")\ny = name in ("pendulum_balance", "ur10")\n'
              'ok = {"angle": 1}\nfine = run("pendulum")\n')
    assert [line for line, _ in _name_keyed(ast.parse(source))] == [1, 2, 3, 4, 5]


@pytest.mark.parametrize("name", BUILT_IN)
def test_every_built_in_task_declares_the_contract(name):
    cls = TASKS.get(name)
    cls.check_declarations()
    names = [c.name for c in cls.coordinates]
    assert all(n in names for n in cls.probe.reads)
    assert len(cls.probe.tolerance) == len(cls.probe.reads)
    if cls.control.kind in ("balance", "swingup"):
        assert dict(zip(names, cls.coordinates))[cls.control.angle].periodic
    for target in (cls.control_task, cls.experiment_task):
        if target is not None:  # a task it runs instead is registered and runs itself
            assert TASKS.get(target).control_task is None


def _task(**overrides):
    """A minimal task class with the declarations ``overrides`` changes (``None``: left out)."""
    body = dict(name="toy", action_dim=1, coordinates=(Coordinate("x", "m"),),
                control_period=0.1, substeps=2, episode_length=4)
    for key, value in overrides.items():
        if value is None:
            body.pop(key)
        else:
            body[key] = value
    abstract = {m: (lambda self, *a, **k: None) for m in
                ("reset", "step", "render", "state", "exploration_policy", "goal_state")}
    return type("Toy", (Task,), {**abstract, **body})


@pytest.mark.parametrize("overrides, message", [
    ({"substeps": None}, "declares no substeps"),
    ({"coordinates": None}, "declares no coordinates"),
    ({"coordinates": ("x",)}, "coordinates: expected a non-empty tuple of Coordinate"),
    ({"coordinates": (Coordinate("x", "m"), Coordinate("x", "m/s"))}, "names must be distinct"),
    ({"state_names": ("x",)}, "sets state_names; declare coordinates"),
    ({"episode_length": 1}, "episode_length: expected an integer >= 2"),
    ({"probe": ProbeSpec(reads=("y",), tolerance=(0.1,))}, r"probe reads \['y'\]"),
    ({"control": ControlReport(kind="balance", angle="x")},
     "control.angle 'x': expected a periodic coordinate"),
    ({"torque_limit": -1.0}, "torque_limit: expected a bound > 0"),
])
def test_a_task_missing_or_mistyping_a_declaration_is_refused_by_name(overrides, message):
    cls = _task(**overrides)
    with pytest.raises(ValueError, match=f"task 'toy' .*{message}"):
        cls.check_declarations()
    with pytest.raises(ValueError, match=message):
        cls()  # building one checks the declarations first


def test_declarations_validate_their_own_fields():
    with pytest.raises(ValueError, match="unit expected a non-empty string"):
        Coordinate("x", "")
    with pytest.raises(ValueError, match="one positive number per coordinate"):
        ProbeSpec(reads=("x", "v"), tolerance=(0.1,))
    with pytest.raises(ValueError, match="kind 'swingup' scores an angle"):
        ControlReport(kind="swingup")
    with pytest.raises(ValueError, match="expected one of"):
        ControlReport(kind="hover")


def test_defaults_of_the_optional_capabilities():
    task = _task()()
    assert task.state_names == ("x",)
    assert task.warnings() == {} and task.recoverable(np.zeros(1)) is None
    assert task.start_configurations() is None and task.step_reward() is None
    with pytest.raises(ValueError, match="task 'toy' has neither start_configurations"):
        task.trial_starts(3)


def test_logged_coordinates_from_a_log_or_its_registered_task():
    pend = TASKS.get("pendulum").coordinates
    recorded = {"task": "pendulum", "state_coordinates": [c.to_dict() for c in pend]}
    assert logged_coordinates(recorded) == pend
    assert logged_coordinates({"task": "pendulum"}) == pend  # a log that does not record them
    with pytest.raises(ValueError, match="state_coordinates: expected a list"):
        logged_coordinates({"task": "pendulum", "state_coordinates": "angle"})
