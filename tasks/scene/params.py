"""Parameters of scene perturbations: a default, a rule, and the check that names both."""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["Param", "check_params"]


@dataclass(frozen=True)
class Param:
    """One parameter of a scene perturbation.

    Attributes:
        name: the ``--corrupt`` key.
        default: its value when not given.
        help: what it sets, with its unit.
        low, high: bounds of a number (``None``: unbounded on that side).
        low_open, high_open: whether a bound is excluded.
        integer: whether the value is a whole number.
        choices: the allowed words of a text parameter (then no bounds).
    """

    name: str
    default: object
    help: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    integer: bool = False
    choices: tuple = ()

    @property
    def rule(self) -> str:
        """The rule as text: ``"in (0, 2]"``, ``"an integer in [1, 8]"``, ``"one of a, b"``."""
        if self.choices:
            return f"one of {', '.join(self.choices)}"
        lo = "-inf" if self.low is None else f"{self.low:g}"
        hi = "inf" if self.high is None else f"{self.high:g}"
        interval = f"{'(' if self.low_open or self.low is None else '['}{lo}, {hi}" \
                   f"{')' if self.high_open or self.high is None else ']'}"
        return f"{'an integer' if self.integer else 'a number'} in {interval}"

    def check(self, kind: str, value):
        """``value`` (a string from the command line, or a number) as this parameter's type;
        a ``ValueError`` naming the kind, the parameter and its rule otherwise."""
        bad = ValueError(f"scene perturbation {kind!r}: {self.name}={value!r} breaks its rule: "
                         f"{self.name} must be {self.rule} ({self.help})")
        if self.choices:
            text = str(value).strip()
            if text not in self.choices:
                raise bad
            return text
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise bad from None
        if isinstance(value, bool) or not math.isfinite(number):
            raise bad
        if self.integer:
            if number != int(number):
                raise bad
            number = int(number)
        if self.low is not None and (number < self.low or (self.low_open and number == self.low)):
            raise bad
        if self.high is not None and (number > self.high or (self.high_open and number == self.high)):
            raise bad
        return number


def check_params(kind: str, params: tuple, given: dict, pairs: tuple = ()) -> tuple:
    """The parameters of ``kind`` as sorted ``(name, value)`` pairs: ``given`` checked against
    ``params`` (a :class:`Param` tuple), defaults for the rest. ``pairs``: ``(low, high)``
    names whose values must satisfy ``low <= high``. An unknown name lists the known ones."""
    known = {p.name: p for p in params}
    unknown = sorted(set(given) - set(known))
    if unknown:
        raise ValueError(f"scene perturbation {kind!r} has no parameter(s) {', '.join(unknown)}; "
                         f"its parameters: {', '.join(known) or '(none)'}")
    values = {name: p.check(kind, given[name]) if name in given else p.default
              for name, p in known.items()}
    for low, high in pairs:
        if values[low] > values[high]:
            raise ValueError(f"scene perturbation {kind!r}: {low}={values[low]} exceeds "
                             f"{high}={values[high]}; the rule is {low} <= {high}")
    return tuple(sorted(values.items()))
