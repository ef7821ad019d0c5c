"""Configuration fields that describe themselves: one table of every node parameter.

A config dataclass declares each field with `param(default, description, check, constraint)`.
That single declaration is used three times:

* `validate(self)` in the dataclass's ``__post_init__`` applies every check, so a config built
  in Python (in-process mode, study, tests) obeys the same rules as a node;
* `param_table(cls)` lists (name, type, default, description, constraint) for the nodes, which
  declare their ROS parameters from it (snn_mh_contract.node_support.declare_table);
* `tools/param_table.py` renders the table into docs/parameters.md, and a test checks that
  the installed YAML files and that document agree with it.

Nested dataclasses (``TrainConfig.mh``) are flattened: their fields become parameters of the
same node, named as they are.

"auto": a parameter whose value may follow from the plant, the task or another parameter says
so with one spelling per kind of value, `AUTO_TEXT`, `AUTO_COUNT` and `AUTO_REAL` (AUTO_RULE
states them for docs/parameters.md).  A parameter that spelled its auto otherwise before keeps
accepting the old spelling (`param(..., old_auto=...)`): the node takes it as the auto and logs
one deprecation line.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

_META_KEY = "snn_mh_param"

# -- "auto": one spelling per kind of value ----------------------------------------------------
AUTO_TEXT = ""  # a string: '' (a word such as workers' 'auto' is a mode of its own, not a default)
AUTO_COUNT = -1  # an integer: -1 (0 is a count: test_episodes 0 runs no test)
AUTO_REAL = math.nan  # a real number: nan, `.nan` in YAML (0 and -1 are values: reward_shift 0)
AUTO_RULE = (
    "A value that can follow from the plant, the task or another parameter is asked for with one "
    "spelling per kind of value: `''` for a string, `-1` for an integer, `.nan` for a real "
    "number; the description says what it becomes. An earlier spelling of a parameter's auto "
    "(listed in its description) is still taken, with one deprecation line in the node's log."
)


def is_auto(value) -> bool:
    """`value` is the auto spelling of its kind (AUTO_TEXT, AUTO_COUNT, AUTO_REAL)."""
    if isinstance(value, bool):
        return False
    if isinstance(value, float):
        return math.isnan(value)
    if isinstance(value, int):
        return value == AUTO_COUNT
    return value == AUTO_TEXT


@dataclass(frozen=True)
class ParamSpec:
    """One row of a node's parameter table."""

    name: str
    type: type  # bool, int, float, str or list (of strings)
    default: Any
    description: str
    constraint: str = ""  # human-readable rule, e.g. "0 < proposal_std < inf"
    check: Callable[[Any], bool] | None = None
    old_auto: tuple = ()  # earlier spellings of this parameter's auto (deprecated, still taken)

    def canonical(self, value) -> tuple[Any, str | None]:
        """(value, None), or (the auto, a one-line deprecation note) for an old auto spelling."""
        if isinstance(value, bool) or value not in self.old_auto:
            return value, None
        auto = {str: AUTO_TEXT, int: AUTO_COUNT, float: AUTO_REAL}[self.type]
        literal = ".nan" if self.type is float else repr(auto)
        return auto, (
            f"parameter {self.name}:={value!r} is deprecated: write {self.name}:={literal}, "
            "the same (auto)"
        )

    def problem(self, value) -> str | None:
        """Why `value` breaks this rule (None if it is fine)."""
        if self.type is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if self.type is list:  # a list of strings (a tuple as a dataclass default)
            if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
                return f"{self.name} must be a list of strings, got {value!r}"
        elif not isinstance(value, self.type) or (self.type is int and isinstance(value, bool)):
            return f"{self.name} must be a {self.type.__name__}, got {value!r}"
        if self.check is not None and not self.check(value):
            return f"{self.name} must be {self.constraint}, got {value!r}"
        return None


Rule = tuple  # (check(value) -> bool, constraint text), as made by the helpers below


def param(
    default,
    description: str,
    rule: Rule | None = None,
    kind: type | None = None,
    old_auto: tuple = (),
):
    """A dataclass field that is also a documented, validated node parameter; `old_auto`:
    earlier spellings of its auto, still taken by the node with a deprecation line."""
    check, constraint = rule if rule is not None else (None, "")
    kind = kind or type(default)
    return dataclasses.field(
        default=default, metadata={_META_KEY: (kind, description, constraint, check, old_auto)}
    )


def _specs(cls, nested: bool = True) -> list[ParamSpec]:
    out = []
    for f in dataclasses.fields(cls):
        meta = f.metadata.get(_META_KEY)
        if meta is not None:
            out.append(ParamSpec(f.name, meta[0], f.default, *meta[1:]))
        elif (
            nested
            and f.default_factory is not dataclasses.MISSING
            and dataclasses.is_dataclass(f.default_factory)
        ):
            out += _specs(f.default_factory)
    return out


def param_table(*classes) -> list[ParamSpec]:
    """Every parameter of the given config dataclasses, nested ones flattened, in order."""
    rows = [spec for cls in classes for spec in _specs(cls)]
    names = [r.name for r in rows]
    duplicated = sorted({n for n in names if names.count(n) > 1})
    if duplicated:
        raise ValueError(f"parameter names declared twice: {duplicated}")
    return rows


def from_flat(cls, values: dict):
    """An instance of config dataclass `cls` built from flat parameter names, as param_table()
    lists them (nested dataclass fields flattened); names that are not its parameters are
    ignored, missing ones take their defaults."""
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.metadata.get(_META_KEY) is not None:
            if f.name in values:
                kwargs[f.name] = values[f.name]
        elif f.default_factory is not dataclasses.MISSING and dataclasses.is_dataclass(
            f.default_factory
        ):
            kwargs[f.name] = from_flat(f.default_factory, values)
    return cls(**kwargs)


def validate(config) -> None:
    """Apply every field's rule; raise ValueError naming the first field that breaks one."""
    for spec in _specs(type(config), nested=False):
        value = getattr(config, spec.name)
        problem = spec.problem(value)
        if problem:
            raise ValueError(problem)
        if spec.type is float and isinstance(value, int) and not isinstance(value, bool):
            object.__setattr__(config, spec.name, float(value))  # 1 and 1.0 mean the same here


# -- common checks, each with the constraint text that explains it ---------------------------
def positive_finite():
    return (lambda v: 0.0 < v < math.inf), "> 0 and finite"


def in_range(lo, hi, lo_open: bool = False, hi_open: bool = False):
    """lo <= v <= hi, with < instead of <= at an open end; the text is interval notation."""

    def check(v):
        return (lo < v if lo_open else lo <= v) and (v < hi if hi_open else v <= hi)

    return check, f"in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"


def realtime_priority_param(who: str):
    """The `realtime_priority` row of a node that sits on a robot's control path (the
    controller; the rig emulator, which is the robot's driver in `make deploy`): as
    ros2_control's controller_manager `thread_priority`, applied by
    snn_mh_contract.node_support.set_realtime_priority."""
    return param(
        0,
        f"SCHED_FIFO priority of every thread of the {who} (1..99, as ros2_control's "
        "thread_priority 50; needs root or CAP_SYS_NICE, else one log line and normal "
        "priority); 0 = normal scheduling",
        in_range(0, 99),
    )


def one_of(choices):
    return (lambda v: v in choices), f"one of {', '.join(map(str, choices))}"
