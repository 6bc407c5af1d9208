"""Scenario files: load, validate and query one study of the double inverted pendulum.

A scenario is a YAML file (the format is documented in ``docs/scenario-format.md``) that fixes
the plant, the weights, the MPC formulation, the state box of the explicit partition, the closed
loop simulation and the controllers to compare. It is read into a frozen :class:`Scenario`
(pydantic) whose fields hold what the file says (angles possibly in degrees, where the key says
``_deg``) and whose methods return SI/radian numpy arrays for the numerical code::

    sc = load_scenario("paper-case1")        # a file, or a packaged scenario name, or None
    Q, R = sc.weight_matrices()              # (6, 6), (1, 1)
    x0 = sc.initial_state()                  # (6,) SI / rad

Every invalid input raises :class:`ScenarioError` listing all problems at once, one line each,
``FILE:LINE: field.path: reason``. The YAML is composed into a node tree first, so every key
keeps its line, duplicate keys are detected (plain PyYAML silently keeps the last one) and
``1e-3`` reads as a float (plain PyYAML reads it as a string).
"""

from __future__ import annotations

import math
import re
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PrivateAttr,
    Strict,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from dipctl.errors import InputError
from dipctl.plant import STATE_NAMES, PlantParameters

__all__ = [
    "DEFAULT_SCENARIO",
    "STATE_NAMES",
    "DEGREE_KEYS",
    "DEFAULT_BOX",
    "ScenarioError",
    "YamlDocument",
    "format_problem",
    "format_path",
    "read_yaml",
    "packaged_scenario_dir",
    "packaged_scenarios",
    "resolve_scenario_path",
    "load_scenario",
    "parse_scenario",
    "scenario_json_schema",
    "Scenario",
    "Plant",
    "Bryson",
    "Weights",
    "MPC",
    "Box",
    "Regions",
    "Disturbance",
    "LinkTorques",
    "Simulation",
    "StateValues",
    "NoiseValues",
    "Measurement",
    "TruePlant",
]


DEFAULT_SCENARIO = "paper-case1"

#: The keys that give an angle component in degrees (or deg/s), and the radian key they replace.
DEGREE_KEYS = {
    "theta1_deg": "theta1",
    "theta2_deg": "theta2",
    "theta1_rate_deg": "theta1_rate",
    "theta2_rate_deg": "theta2_rate",
}


def _degree_conflicts(values) -> list:
    """Problems for a mapping of state components that gives an angle in rad and in degrees."""
    return [((deg,), f"give {rad} (rad) or {deg} (degrees), not both")
            for deg, rad in DEGREE_KEYS.items()
            if getattr(values, deg) is not None and getattr(values, rad) is not None]


#: Half-widths of the default state box of the partition (m, rad, m/s, rad/s), component order.
DEFAULT_BOX = {
    "cart": 0.5,
    "theta1": 0.5,
    "theta2": 0.5,
    "cart_velocity": 2.0,
    "theta1_rate": 5.0,
    "theta2_rate": 5.0,
}

_STATE_INDEX = {name: i for i, name in enumerate(STATE_NAMES)}
_TOP = "(top level)"


# --------------------------------------------------------------------------------------------
# Problems and errors


class ScenarioError(InputError):
    """An invalid scenario: missing file, malformed YAML or invalid values.

    Subclasses :class:`dipctl.errors.InputError` and therefore :class:`ValueError`.

    Attributes
    ----------
    problems : list of str
        One line per problem, ``FILE:LINE: field.path: reason``; ``str(err)`` joins them with
        newlines. LINE is 1-based, or 0 when the problem has no line (a file that cannot be read).
    """


def format_path(path: tuple | str) -> str:
    """Write a field path as the dotted form used in messages (``mpc.input_bounds.0``).

    Parameters
    ----------
    path : tuple or str
        Keys and list indices from the top of the document, or an already written path.

    Returns
    -------
    str
        The dotted path, or ``"(top level)"`` for the empty path.
    """
    if isinstance(path, str):
        return path or _TOP
    return ".".join(str(part) for part in path) or _TOP


def format_problem(source: str | Path, line: int | None, path: tuple | str, reason: str) -> str:
    """Format one problem as ``FILE:LINE: field.path: reason``.

    Parameters
    ----------
    source : str or Path
        The file (or other source name) the problem is in.
    line : int or None
        1-based line; ``None`` or 0 when the problem has no line.
    path : tuple or str
        Field path (see :func:`format_path`).
    reason : str
        What is wrong, and preferably what would be right.

    Returns
    -------
    str
    """
    return f"{source}:{line or 0}: {format_path(path)}: {reason}"


# --------------------------------------------------------------------------------------------
# YAML with lines


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, also reading ``1e-3``, ``5E3`` and ``1.0e4`` as floats.

    PyYAML implements YAML 1.1, whose float pattern needs a dot and a signed exponent, so
    ``1e-3`` would otherwise be the string ``"1e-3"``.
    """


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9][0-9_]*)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


@dataclass(frozen=True)
class YamlDocument:
    """A YAML document read with the line of every key and list item.

    Attributes
    ----------
    source : str
        Name of the file (used in messages).
    data : object
        The constructed document (``None`` for an empty one).
    lines : dict
        Path (tuple of keys and indices) -> 1-based line of that key or item; ``()`` is the line
        where the document's top node starts. For a duplicate key, the line of the last
        occurrence (the value that is kept).
    problems : tuple of (int, str)
        Problems found in the node tree (duplicate keys) as (line, formatted problem).
    """

    source: str
    data: Any
    lines: dict[tuple, int]
    problems: tuple[tuple[int, str], ...] = ()

    def line_of(self, path: tuple, exact: bool = False) -> int | None:
        """The line of a field path.

        Parameters
        ----------
        path : tuple
            Keys and list indices from the top of the document.
        exact : bool
            If true, return ``None`` when the path itself is not in the document; otherwise fall
            back to its nearest ancestor that is (for a missing key: its parent mapping).

        Returns
        -------
        int or None
        """
        path = tuple(path)
        if exact:
            return self.lines.get(path)
        while path not in self.lines and path:
            path = path[:-1]
        return self.lines.get(path)


def _key_of(node: yaml.Node) -> Any:
    """The Python value of a mapping key node, as the constructor will build it (scalars)."""
    if not isinstance(node, yaml.ScalarNode):
        return f"<{node.id} key>"
    if node.tag == "tag:yaml.org,2002:int":
        try:
            return int(node.value.replace("_", ""), 0)
        except ValueError:
            return node.value
    if node.tag == "tag:yaml.org,2002:bool":
        return node.value.lower() in ("yes", "true", "on", "y")
    if node.tag == "tag:yaml.org,2002:null":
        return None
    return node.value


#: Deepest nesting accepted; a scenario needs 5. Deeper documents are refused by line, rather
#: than exhausting Python's recursion limit somewhere in PyYAML or pydantic.
MAX_DEPTH = 32


def _walk(node, path, lines, problems, source, seen) -> None:
    """Record the line of every key and item below ``node``; report duplicate keys."""
    if id(node) in seen:  # an alias: already walked (also guards against cycles)
        return
    seen.add(id(node))
    if len(path) > MAX_DEPTH:
        line = node.start_mark.line + 1
        reason = f"nested deeper than {MAX_DEPTH} levels (a scenario needs at most 5)"
        problems.append((line, format_problem(source, line, path[:3] + ("...",), reason)))
        raise _TooDeep
    if isinstance(node, yaml.MappingNode):
        first_line: dict[Any, int] = {}
        for key_node, value_node in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = _key_of(key_node)
            line = key_node.start_mark.line + 1
            child = (*path, key)
            if key in first_line:
                reason = (
                    f"duplicate key (first given on line {first_line[key]}); "
                    "remove one of them (YAML would silently keep only the last)"
                )
                problems.append((line, format_problem(source, line, child, reason)))
            else:
                first_line[key] = line
            lines[child] = line
            _walk(value_node, child, lines, problems, source, seen)
    elif isinstance(node, yaml.SequenceNode):
        for index, item in enumerate(node.value):
            child = (*path, index)
            lines[child] = item.start_mark.line + 1
            _walk(item, child, lines, problems, source, seen)


class _TooDeep(Exception):
    """Raised by :func:`_walk` past :data:`MAX_DEPTH` (the problem is already recorded)."""


def read_yaml(text: str, source: str = "<string>") -> YamlDocument:
    """Read one YAML document, keeping the line of every key and detecting duplicate keys.

    Parameters
    ----------
    text : str
        The YAML text.
    source : str
        Name used in messages.

    Returns
    -------
    YamlDocument
        Duplicate keys are reported in ``problems`` (not raised), so that the caller can report
        them together with its own problems.

    Raises
    ------
    ScenarioError
        If the text is not well-formed YAML (with the line of the error), or holds several
        documents.
    """
    loader = _Loader(text)
    try:
        try:
            node = loader.get_single_node()
        except RecursionError:
            # PyYAML composes nested nodes recursively: ~300 levels exhaust the stack.
            line = loader.line + 1
            reason = f"nested too deeply to read (deeper than {MAX_DEPTH} levels is refused)"
            raise ScenarioError([format_problem(source, line, "yaml", reason)]) from None
        lines: dict[tuple, int] = {}
        problems: list[tuple[int, str]] = []
        if node is not None:
            lines[()] = node.start_mark.line + 1
            try:
                _walk(node, (), lines, problems, source, set())
            except _TooDeep:
                raise ScenarioError([problems[-1][1]]) from None
        data = loader.construct_document(node) if node is not None else None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark is not None else 0
        reason = exc.problem or str(exc)
        if exc.context and reason.startswith("but "):
            reason = f"{exc.context}, {reason}"
        elif exc.context:
            reason = f"{reason} ({exc.context})"
        raise ScenarioError([format_problem(source, line, "yaml", reason)]) from None
    except yaml.YAMLError as exc:
        raise ScenarioError([format_problem(source, 0, "yaml", str(exc))]) from None
    finally:
        loader.dispose()
    return YamlDocument(source=source, data=data, lines=lines, problems=tuple(problems))


# --------------------------------------------------------------------------------------------
# Value types and validation helpers

Real = Annotated[float, Strict()]
PositiveReal = Annotated[float, Strict(), Field(gt=0)]
NonNegativeReal = Annotated[float, Strict(), Field(ge=0)]
PositiveInt = Annotated[int, Strict(), Field(ge=1)]
Text = Annotated[str, Strict()]
Flag = Annotated[bool, Strict()]
Interval = tuple[Real, Real]


def _between(lo: float, hi: float, *, open_low: bool = False, kind=float) -> Any:
    """A strict number in ``[lo, hi]`` (``(lo, hi]`` with ``open_low``): the limits below.

    The check is ours rather than pydantic's ``ge``/``le`` so that the message reads
    ``must be between 0.001 and 1000`` (pydantic writes 1e-12 as 0.000000000001).
    """
    rule = f"> {lo:g} and <= {hi:g}" if open_low else f"between {lo:g} and {hi:g}"

    def check(value):
        if not ((lo < value) if open_low else (lo <= value)) or not value <= hi:
            # A sign error is named as such; a value of the right sign gets the range.
            sign = kind is float and lo >= 0 and value <= 0 and (lo > 0 or open_low)
            text = "greater than 0" if sign else rule
            raise PydanticCustomError("dipctl_range", "must be {rule}, got {value}",
                                      {"rule": text, "value": f"{value:g}"})
        return value

    limits = {"exclusiveMinimum" if open_low else "minimum": lo, "maximum": hi}
    return Annotated[kind, Strict(), AfterValidator(check), Field(json_schema_extra=limits)]


# Limits that hold. Each keeps a value where the model is physical and the numbers computable;
# docs/scenario-format.md ("Limits") says why each is where it is.
#: Masses (kg) and lengths (m): a bench-top to a crane-sized rig; outside, the mass matrix's
#: entries (m L^2 against m) differ by more than double precision resolves.
Mass = _between(1e-3, 1e3)
Length = _between(1e-2, 1e2)
Damping = _between(0.0, 1e3)
Gravity = _between(1e-2, 1e2)
#: 10 us to 1 s (and fine enough for the plant's fastest unstable mode, checked on Scenario).
SampleTime = _between(1e-5, 1.0)
#: Prediction steps: 2000 is 10 s at the study's 5 ms; the condensed QP holds (N+1) x 6 x
#: (6 + Nu) numbers per prediction matrix (5 MB at the limits).
Horizon = _between(1, 2000, kind=int)
#: Free moves: nz = Nu (+1) decision variables; the partition grows exponentially with it.
ControlHorizon = _between(1, 50, kind=int)
#: Forces (N), positions (m): far past any actuator or track, where the QP's scaling still holds.
Force = _between(-1e6, 1e6)
Position = _between(-1e3, 1e3)
ForceInterval = tuple[Force, Force]
PositionInterval = tuple[Position, Position]
#: Simulated samples (duration / sample_time) and RK4 steps (times substeps): the trajectory
#: is (samples + 1) x 6 float64 (48 MB at the limit) and each RK4 step costs ~20 us.
MAX_SAMPLES = 1_000_000
MAX_RK4_STEPS = 10_000_000
Substeps = _between(1, 1000, kind=int)
#: Constraint rows of the condensed QP (2 per bounded input or cart step): the explicit
#: engine's set-up solves small LPs over every row and pair of rows before its time limit
#: applies (4006 rows: 60 s; 1006 rows: see docs/scenario-format.md), and 1000 rows is over 3x
#: the largest study problem (306).
MAX_ROWS = 1000
#: Rows x (free moves + 6 states) of the condensed constraints: the set-up's LPs grow with both
#: (1000 rows x 50 moves overran a 5 s limit by ~30 s); 20000 is 7x the study's largest (2754).
MAX_QP_SIZE = 20000
#: |lambda| Ts, lambda the plant's fastest unstable eigenvalue: a sample must resolve it.
MAX_LAMBDA_TS = 2.0
#: lambda N Ts for a hold/zero tail: the predictions grow as exp(lambda N Ts) and the condensed
#: Hessian's condition number as about exp(2.6 lambda N Ts): 12 is about 1e13 (the study: 8.0,
#: 5e9); beyond ~15 its Cholesky factorisation fails in double precision.
MAX_LAMBDA_PREVIEW = 12.0
#: Link rate x RK4 step (rad) allowed in a state given to the simulation: at 2 rad per step the
#: integration of the study's plant diverges, at 1 it holds; 0.5 leaves a margin.
MAX_TURN_PER_STEP = 0.5
#: Angle a full input adds to a link in one RK4 step (|B_rate| u_max h^2, rad): the study's is
#: 0.0017; a light rig driven with 1e6 N turns its links by 5e4 rad per step and diverges.
MAX_KICK_PER_STEP = 0.1
#: Largest |value| (SI, rad) of a state component given anywhere (initial state, disturbance,
#: box): the linear model and the integrator are meaningless far before it.
MAX_STATE = 1e3


def _fail(problems: list[tuple[tuple, str]]) -> typing.NoReturn:
    """Raise a validation error carrying one or more (sub-path, reason) problems.

    The sub-paths are relative to where the validator runs; :func:`parse_scenario` appends them
    to the error's location so that each problem points at its own key.
    """
    raise PydanticCustomError(
        "dipctl",
        "{reason}",
        {"reason": "; ".join(reason for _, reason in problems), "problems": problems},
    )


def _size(n_bytes: float) -> str:
    """A byte count for a message: 1.46 TiB."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n_bytes < 1024 or unit == "TiB":
            return f"{n_bytes:.3g} {unit}"
        n_bytes /= 1024
    return ""  # not reached


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _check_interval(value: tuple[float, float] | None) -> None:
    if value is not None and not value[0] < value[1]:
        _fail([((), f"lower {value[0]:g} must be < upper {value[1]:g}")])


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


# --------------------------------------------------------------------------------------------
# State mappings


class StateValues(_Model):
    """Values for some of the six state components (those not given are ``None``).

    The angle components may be given in degrees (deg/s) with the ``_deg`` keys instead; giving
    both ``theta1`` and ``theta1_deg`` is an error. :meth:`si` returns SI/radian values.
    """

    value_rule: ClassVar[str] = "finite"

    cart: Real | None = Field(None, description="cart position (m)")
    theta1: Real | None = Field(None, description="lower link angle from upright (rad)")
    theta2: Real | None = Field(None, description="upper link angle from upright (rad)")
    cart_velocity: Real | None = Field(None, description="cart velocity (m/s)")
    theta1_rate: Real | None = Field(None, description="lower link angular rate (rad/s)")
    theta2_rate: Real | None = Field(None, description="upper link angular rate (rad/s)")
    theta1_deg: Real | None = Field(None, description="theta1 in degrees (instead of theta1)")
    theta2_deg: Real | None = Field(None, description="theta2 in degrees (instead of theta2)")
    theta1_rate_deg: Real | None = Field(
        None, description="theta1_rate in deg/s (instead of theta1_rate)"
    )
    theta2_rate_deg: Real | None = Field(
        None, description="theta2_rate in deg/s (instead of theta2_rate)"
    )

    @model_validator(mode="after")
    def _check_values(self):
        problems = _degree_conflicts(self)
        for key in type(self).model_fields:
            value = getattr(self, key)
            if value is None:
                continue
            si = math.radians(value) if key in DEGREE_KEYS else value
            if self.value_rule != "share" and not abs(si) <= MAX_STATE:
                unit = "deg" if key in DEGREE_KEYS else "SI units"
                limit = math.degrees(MAX_STATE) if key in DEGREE_KEYS else MAX_STATE
                problems.append(((key,), f"must be within ±{limit:g} ({unit}), got {value:g}"))
            elif self.value_rule == "positive" and not value > 0:
                problems.append(((key,), f"must be > 0 (got {value:g})"))
            elif self.value_rule == "positive" and not si >= 1e-6:
                problems.append(((key,), f"must be >= 1e-06 in SI units (got {value:g})"))
            elif self.value_rule == "noise" and not value >= 0:
                problems.append(((key,), f"must be >= 0 (a standard deviation), got {value:g}"))
            elif self.value_rule == "share":
                if key in DEGREE_KEYS:
                    rad = DEGREE_KEYS[key]
                    problems.append(((key,), f"a share has no unit: write {rad}, not {key}"))
                elif not 0 <= value <= 1e6:
                    problems.append(((key,), f"must be between 0 and 1e6 (got {value:g})"))
        if problems:
            _fail(problems)
        return self

    def given(self) -> dict[str, float]:
        """The components given, by the key used in the file."""
        return {key: v for key in type(self).model_fields if (v := getattr(self, key)) is not None}

    def si(self) -> dict[int, float]:
        """The components given, as state index -> value in SI units and radians.

        Returns
        -------
        dict of int to float
            Index into ``x = [cart, theta1, theta2, cart_velocity, theta1_rate, theta2_rate]``.
        """
        values = {}
        for key, value in self.given().items():
            if key in DEGREE_KEYS:
                values[_STATE_INDEX[DEGREE_KEYS[key]]] = math.radians(value)
            else:
                values[_STATE_INDEX[key]] = float(value)
        return dict(sorted(values.items()))


class PositiveStateValues(StateValues):
    """State values that must all be > 0 (largest acceptable values for Bryson's rule)."""

    value_rule: ClassVar[str] = "positive"


class NoiseValues(StateValues):
    """Standard deviations (>= 0) of the measurement noise per state component (SI or _deg)."""

    value_rule: ClassVar[str] = "noise"


class ShareValues(StateValues):
    """Dimensionless shares (>= 0) per state component; ``_deg`` keys are not accepted."""

    value_rule: ClassVar[str] = "share"


# --------------------------------------------------------------------------------------------
# Sections


class Plant(_Model):
    """Physical parameters of the cart and the two links (Table 1 of the study)."""

    cart_mass: Mass = Field(0.4, description="cart mass m (kg), 0.001..1000")
    link1_mass: Mass = Field(0.2, description="lower link mass m1 (kg), 0.001..1000")
    link2_mass: Mass = Field(0.2, description="upper link mass m2 (kg), 0.001..1000")
    link1_length: Length = Field(0.5, description="lower link length L1 (m), 0.01..100")
    link2_length: Length = Field(0.5, description="upper link length L2 (m), 0.01..100")
    cart_friction: Damping = Field(
        0.003, description="viscous cart friction v1 (N s/m), 0..1000"
    )
    link1_damping: Damping = Field(
        0.002, description="damping at the cart pivot v2 (N m s/rad), 0..1000"
    )
    link2_damping: Damping = Field(
        0.002, description="damping at the joint between the links v3 (N m s/rad), 0..1000"
    )
    gravity: Gravity = Field(9.81, description="gravitational acceleration g (m/s^2), 0.01..100")
    damping: Literal["absolute", "relative"] = Field(
        "absolute",
        description="link damping on absolute angle rates (the study) or on relative joint rates",
    )


_STUDY_STATE_MAX = PositiveStateValues(cart=0.5, theta1_deg=360.0, theta2_deg=360.0)
_STUDY_STATE_SHARE = ShareValues(cart=0.25, theta1=0.375, theta2=0.375)


class Bryson(_Model):
    """Bryson's rule (study eq. 36-37): ``q_i = share_i / max_i^2``, ``r = share_u / u_max^2``."""

    state_max: PositiveStateValues = Field(
        _STUDY_STATE_MAX,
        description="largest acceptable value of each weighted state component (m, rad or deg)",
    )
    state_share: ShareValues = Field(
        _STUDY_STATE_SHARE,
        description="beta_i^2 per component, >= 0; components not listed get 0",
    )
    input_max: _between(1e-6, 1e6) = Field(
        12.0, description="largest acceptable input u_max (N), 1e-6..1e6")
    input_share: _between(1e-6, 1e6) = Field(1.0, description="gamma^2 of the input, 1e-6..1e6")

    @model_validator(mode="after")
    def _check_maxima(self):
        maxima = self.state_max.si()
        problems = []
        for key, share in self.state_share.given().items():
            if share > 0 and _STATE_INDEX[key] not in maxima:
                problems.append(
                    (("state_share", key), f"share > 0 needs a state_max for {key} (or its _deg)")
                )
        if problems:
            _fail(problems)
        return self

    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """The weights of Bryson's rule.

        Returns
        -------
        Q : ndarray, shape (6, 6)
            ``diag(share_i / max_i^2)`` with the maxima in SI/radians (0 where no share).
        R : ndarray, shape (1, 1)
            ``input_share / input_max^2``.
        """
        maxima = self.state_max.si()
        q = np.zeros(len(STATE_NAMES))
        for index, share in self.state_share.si().items():
            if share > 0:
                q[index] = share / maxima[index] ** 2
        r = self.input_share / self.input_max**2
        return np.diag(q), np.array([[r]])


def _matrix_input(value: Any) -> Any:
    """Turn a flat list of 6 numbers into the diagonal matrix it stands for."""
    if isinstance(value, list | tuple) and value and not any(
        isinstance(e, list | tuple) for e in value
    ):
        n = len(STATE_NAMES)
        if len(value) != n:
            raise PydanticCustomError(
                "dipctl_shape",
                "a diagonal must have {n} entries, got {got}",
                {"n": n, "got": len(value)},
            )
        return [[value[i] if i == j else 0.0 for j in range(n)] for i in range(n)]
    return value


def _between_check(value, lo, hi):
    if not value > 0:
        raise PydanticCustomError("dipctl_range", "must be greater than 0, got {value}",
                                  {"value": f"{value:g}"})
    if not lo <= value <= hi:
        raise PydanticCustomError("dipctl_range", "must be between {lo} and {hi}, got {value}",
                                  {"lo": f"{lo:g}", "hi": f"{hi:g}", "value": f"{value:g}"})
    return value


def _scalar_input(value: Any) -> Any:
    """Accept ``[[r]]`` for a 1x1 matrix."""
    if isinstance(value, list | tuple):
        if len(value) == 1 and isinstance(value[0], list | tuple) and len(value[0]) == 1:
            return value[0][0]
        raise PydanticCustomError(
            "dipctl_shape", "must be a number or a 1x1 matrix [[r]] (there is one input)"
        )
    return value


Matrix6 = Annotated[
    tuple[tuple[Real, ...], ...],
    BeforeValidator(_matrix_input, json_schema_input_type=list[list[float]] | list[float]),
]
Scalar1 = Annotated[
    float,
    Strict(),
    AfterValidator(lambda r: _between_check(r, 1e-12, 1e12)),
    BeforeValidator(_scalar_input, json_schema_input_type=float | list[list[float]]),
]


class Weights(_Model):
    """Stage weights: either ``bryson`` or both ``Q`` and ``R`` (default: the study's Bryson)."""

    bryson: Bryson | None = Field(None, description="weights by Bryson's rule (the default)")
    Q: Matrix6 | None = Field(
        None, description="state weight: 6x6 symmetric PSD matrix, or its 6 diagonal entries, "
        "entries within ±1e12"
    )
    R: Scalar1 | None = Field(
        None, description="input weight (1/N^2): a number or [[r]], 1e-12..1e12")

    @model_validator(mode="before")
    @classmethod
    def _default_bryson(cls, data: Any) -> Any:
        if isinstance(data, dict) and not any(k in data for k in ("bryson", "Q", "R")):
            return {**data, "bryson": {}}
        return data

    @field_validator("Q")
    @classmethod
    def _check_q(cls, value):
        if value is None:
            return value
        n = len(STATE_NAMES)
        if len(value) != n or any(len(row) != n for row in value):
            shape = f"{len(value)} rows of lengths {[len(row) for row in value]}"
            reason = f"must be a {n}x{n} matrix or a list of {n} diagonal entries, got {shape}"
            _fail([((), reason)])
        q = np.array(value, dtype=float)
        if not np.abs(q).max() <= 1e12:
            _fail([((), f"entries must be within ±1e12, got {np.abs(q).max():g}")])
        scale = max(1.0, float(np.abs(q).max()))
        asym = np.abs(q - q.T)
        if asym.max() > 1e-12 * scale:
            i, j = np.unravel_index(int(np.argmax(asym)), asym.shape)
            _fail([((), f"must be symmetric: Q[{i}][{j}] = {q[i, j]:g} but Q[{j}][{i}] = "
                        f"{q[j, i]:g} (rows and columns counted from 0)")])
        smallest = float(np.linalg.eigvalsh(q).min())
        if smallest < -1e-12 * scale:
            _fail([((), f"must be positive semidefinite: its smallest eigenvalue is {smallest:g}")])
        return value

    @model_validator(mode="after")
    def _check_choice(self):
        explicit = self.Q is not None or self.R is not None
        if self.bryson is not None and explicit:
            key = "Q" if self.Q is not None else "R"
            _fail([((key,), "give either bryson or Q and R, not both")])
        if explicit and (self.Q is None or self.R is None):
            missing = "Q" if self.Q is None else "R"
            _fail([((missing,), "Q and R must be given together")])
        if not explicit and self.bryson is None:
            reason = "must be a mapping (omit weights for the study's Bryson weights)"
            _fail([(("bryson",), reason)])
        return self

    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """``Q`` (6, 6) and ``R`` (1, 1) as float arrays."""
        if self.Q is not None:
            return np.array(self.Q, dtype=float), np.array([[self.R]], dtype=float)
        return self.bryson.matrices()


class MPC(_Model):
    """The MPC formulation (study section 5): horizons, tail convention and constraints."""

    horizon: Horizon = Field(150, description="prediction horizon N (steps), 1..2000; with "
                             "tail hold or zero also lambda N Ts <= 12 (see the format reference)")
    control_horizon: ControlHorizon = Field(
        3, description="control horizon Nu (free moves), 1 <= Nu <= N, at most 50"
    )
    tail: Literal["hold", "zero", "lqr"] = Field(
        "hold", description="inputs after Nu: hold the last move, zero, or u = -K x"
    )
    input_bounds: ForceInterval = Field(
        (-12.0, 12.0),
        description="[lower, upper] bounds of the free moves (N), lower < upper, within ±1e6",
    )
    tail_input_bounds: Flag = Field(False, description="also bound the tail inputs (tail lqr)")
    cart_bounds: PositionInterval | None = Field(
        None,
        description="null or [lower, upper] bounds of the predicted cart position (m), "
        "within ±1000",
    )
    cart_bound_steps: PositiveInt | None = Field(
        None, description="null (all steps 1..N) or bound only the predicted steps 1..this"
    )
    cart_constraint: Literal["hard", "soft"] = Field(
        "hard", description="hard, or soft with a penalised slack"
    )
    soft_penalty: _between(0.0, 1e12, open_low=True) = Field(
        1.0e4, description="exact-penalty weight of the slack of a soft cart bound, > 0, <= 1e12"
    )
    input_rate_bound: _between(0.0, 1e6, open_low=True) | None = Field(
        None, description="null, or du_max (N per step): |u_k - u_(k-1)| <= du_max on the Nu "
        "free moves, u_(-1) the input applied at the previous sample (0 before the first)"
    )
    terminal_weight: Literal["dare", "q"] = Field(
        "dare", description="terminal weight P: the DARE solution (the LQR's cost-to-go), or Q"
    )
    terminal_set: Literal["none", "lqr_admissible"] = Field(
        "none", description="none, or x_N in the maximal output-admissible set of the LQR "
        "closed loop under the input (and cart) bounds (Gilbert and Tan 1991)"
    )

    @field_validator("control_horizon")
    @classmethod
    def _check_control_horizon(cls, value: int, info: ValidationInfo) -> int:
        horizon = info.data.get("horizon")
        if horizon is not None and value > horizon:
            _fail([((), f"must be <= horizon (N = {horizon}), got {value}")])
        return value

    @field_validator("input_bounds")
    @classmethod
    def _check_input_bounds(cls, value):
        _check_interval(value)
        return value

    @field_validator("cart_bounds")
    @classmethod
    def _check_cart_bounds(cls, value):
        _check_interval(value)
        return value

    @field_validator("cart_bound_steps")
    @classmethod
    def _check_steps(cls, value: int | None, info: ValidationInfo) -> int | None:
        horizon = info.data.get("horizon")
        if value is not None and horizon is not None and value > horizon:
            _fail([((), f"must be <= horizon (N = {horizon}), got {value}")])
        return value

    @model_validator(mode="after")
    def _check_cart_options(self):
        if self.cart_bound_steps is not None and self.cart_bounds is None:
            _fail([(("cart_bound_steps",), "is set but cart_bounds is null: give both or neither")])
        return self


def _box_input(value: Any) -> Any:
    """Turn a single number ``b`` into the interval ``[-b, b]``."""
    if value is None or isinstance(value, list | tuple):
        return value
    if not _is_number(value):
        raise PydanticCustomError(
            "dipctl_box", "must be a number b > 0 (meaning [-b, b]) or [lower, upper]"
        )
    if not math.isfinite(value):
        raise PydanticCustomError("dipctl_box", "must be a finite number")
    if not value > 0:
        raise PydanticCustomError(
            "dipctl_box", "a single number b means [-b, b] and must be > 0 (got {value})",
            {"value": value},
        )
    return (-float(value), float(value))


BoxInterval = Annotated[
    Interval, BeforeValidator(_box_input, json_schema_input_type=float | list[float])
]


class Box(_Model):
    """The state box of the explicit partition: per component ``b`` (= ``[-b, b]``) or a pair.

    Components not given take :data:`DEFAULT_BOX`. Every interval must contain 0 (the upright
    equilibrium) strictly inside.
    """

    cart: BoxInterval | None = Field(None, description="cart position (m); default 0.5")
    theta1: BoxInterval | None = Field(None, description="theta1 (rad); default 0.5")
    theta2: BoxInterval | None = Field(None, description="theta2 (rad); default 0.5")
    cart_velocity: BoxInterval | None = Field(None, description="cart velocity (m/s); default 2")
    theta1_rate: BoxInterval | None = Field(None, description="theta1 rate (rad/s); default 5")
    theta2_rate: BoxInterval | None = Field(None, description="theta2 rate (rad/s); default 5")
    theta1_deg: BoxInterval | None = Field(None, description="theta1 in degrees")
    theta2_deg: BoxInterval | None = Field(None, description="theta2 in degrees")
    theta1_rate_deg: BoxInterval | None = Field(None, description="theta1 rate in deg/s")
    theta2_rate_deg: BoxInterval | None = Field(None, description="theta2 rate in deg/s")
    setpoint: Interval | None = Field(
        None, description="[lo, hi] cart setpoints (m) the partition serves, when the setpoint "
        "is a parameter of the law (setpoints and a cart bound); default the cart bound range")
    previous_input: Interval | None = Field(
        None, description="[lo, hi] previous inputs (N) the partition serves, when the previous "
        "input is a parameter (input_rate_bound); default the input bounds")

    #: Fields that are not state components (parameters of the law besides the state).
    PARAMETER_KEYS: ClassVar[tuple[str, ...]] = ("setpoint", "previous_input")

    @model_validator(mode="after")
    def _check_box(self):
        problems = _degree_conflicts(self)
        for key in self.PARAMETER_KEYS:
            interval = getattr(self, key)
            if interval is not None and not max(abs(interval[0]), abs(interval[1])) <= 1e6:
                problems.append(((key,), f"must be within ±1e6, got {list(interval)}"))
            elif interval is not None and not interval[0] < interval[1]:
                problems.append(((key,), f"lower {interval[0]:g} must be < upper "
                                 f"{interval[1]:g}"))
        for key in type(self).model_fields:
            interval = getattr(self, key)
            if interval is None or key in self.PARAMETER_KEYS:
                continue
            lower, upper = interval
            scale = math.radians(1.0) if key in DEGREE_KEYS else 1.0
            if not max(abs(lower), abs(upper)) * scale <= MAX_STATE:
                limit = MAX_STATE / scale
                problems.append(((key,), f"must be within ±{limit:g}, got [{lower:g}, {upper:g}]"))
            elif not lower < upper:
                problems.append(((key,), f"lower {lower:g} must be < upper {upper:g}"))
            elif not lower < 0 < upper:
                problems.append(
                    ((key,), f"[{lower:g}, {upper:g}] must contain 0 (the equilibrium) inside")
                )
        if problems:
            _fail(problems)
        return self

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper corners of the box, SI/radians, shape (6,) each."""
        lower = np.array([-DEFAULT_BOX[name] for name in STATE_NAMES])
        upper = np.array([DEFAULT_BOX[name] for name in STATE_NAMES])
        for key in type(self).model_fields:
            interval = getattr(self, key)
            if interval is None or key in self.PARAMETER_KEYS:
                continue
            if key in DEGREE_KEYS:
                index = _STATE_INDEX[DEGREE_KEYS[key]]
                interval = (math.radians(interval[0]), math.radians(interval[1]))
            else:
                index = _STATE_INDEX[key]
            lower[index], upper[index] = interval
        return lower, upper


class Regions(_Model):
    """How the explicit partition is computed and used."""

    box: Box = Field(Box(), description="the state box over which the partition is computed, "
                       "each bound within ±1000 (SI)")
    tolerance: _between(1e-12, 0.1) = Field(
        1.0e-6,
        description="Chebyshev radius (box scaled to [-1, 1]) below which a region is dropped, "
        "1e-12..0.1",
    )
    max_regions: _between(1, 1_000_000, kind=int) = Field(
        100000, description="stop the build beyond this many regions, 1..1000000")
    time_limit: _between(0.0, 1e6, open_low=True) = Field(
        600.0, description="stop the build after this long (s), > 0, <= 1e6")
    outside: Literal["lqr", "mpc", "nearest", "soft"] = Field(
        "mpc",
        description="fallback of the explicit law outside its partition: mpc (the exact online "
        "QP, the default), lqr, nearest or soft (opt-in, for targets without a QP solver)",
    )


#: Couples on the links (N m): the same range as the forces.
Torque = _between(-1e6, 1e6)
#: How long a force or couple is held (s): from a tap to any run.
HoldTime = _between(0.0, 1e6, open_low=True)


class LinkTorques(_Model):
    """External couples on the links (N m), each on its own link's absolute angle."""

    theta1: Torque | None = Field(None, description="couple on the lower link (N m), +theta1")
    theta2: Torque | None = Field(None, description="couple on the upper link (N m), +theta2")


class Disturbance(_Model):
    """One disturbance: set state components at ``time`` (study case 4), or push.

    ``{time, set}`` overwrites the listed state components at ``time``. ``{time, force,
    duration}`` holds a force on the cart and ``{time, torque, duration}`` couples on the links
    (both may be given in one entry) over ``[time, time + duration)``, inside the integration
    (switched at the exact instants, also within a sample).
    """

    time: NonNegativeReal = Field(description="when (s), 0 <= time <= simulation.duration")
    set: StateValues | None = Field(
        None, description="state components and the values they are set to")
    force: Force | None = Field(
        None, description="force on the cart (N), held for duration, within ±1e6")
    torque: LinkTorques | None = Field(
        None, description="couples on the links (N m), held for duration, within ±1e6")
    duration: HoldTime | None = Field(
        None, description="how long force/torque is held (s), > 0, <= 1e6")

    @model_validator(mode="after")
    def _check_kind(self):
        push = self.force is not None or self.torque is not None
        if self.set is not None and (push or self.duration is not None):
            key = "duration" if not push else ("force" if self.force is not None else "torque")
            _fail([((key,), "a disturbance either sets states (set) or pushes (force/torque "
                            "with duration): write two entries")])
        if self.set is None and not push:
            _fail([((), "give set (state values), or force and/or torque with duration")])
        if self.set is not None and not self.set.given():
            _fail([(("set",), "must give at least one state component")])
        if push and self.duration is None:
            _fail([(("duration",), "required with force or torque: how long it is held (s)")])
        if self.torque is not None and self.torque.theta1 is None and self.torque.theta2 is None:
            _fail([(("torque",), "must give theta1 and/or theta2 (N m)")])
        return self


class Setpoint(_Model):
    """From ``time`` on, the cart setpoint is ``cart`` (until the next entry)."""

    time: NonNegativeReal = Field(description="when (s), 0 <= time <= simulation.duration")
    cart: Position = Field(description="cart setpoint (m), within ±1000")


class Simulation(_Model):
    """The closed loop on the nonlinear plant."""

    duration: PositiveReal = Field(
        10.0, description="simulated time (s), >= sample_time, at most 1000000 samples")
    substeps: Substeps = Field(
        1, description="RK4 sub-steps per sample, 1..1000, at most 1e7 RK4 steps in all")
    initial_state: StateValues = Field(
        StateValues(), description="initial state; components not given are 0; each within "
        "±1000 (SI), and a link rate times the RK4 step at most 0.5 rad"
    )
    disturbances: tuple[Disturbance, ...] = Field(
        (), description="state resets ({time, set}, values as for initial_state) and pushes "
        "({time, force and/or torque, duration})")
    setpoints: tuple[Setpoint, ...] = Field(
        (), description="cart setpoint schedule: from each entry's time on, the cart is "
        "driven to its position; 0 m before the first entry")

    @field_validator("disturbances")
    @classmethod
    def _check_times(cls, value, info: ValidationInfo):
        duration = info.data.get("duration")
        if duration is None:
            return value
        problems = [
            ((i, "time"), f"must be <= simulation.duration ({duration:g} s), got {d.time:g}")
            for i, d in enumerate(value)
            if d.time > duration
        ]
        if problems:
            _fail(problems)
        return value

    @field_validator("setpoints")
    @classmethod
    def _check_setpoints(cls, value, info: ValidationInfo):
        duration = info.data.get("duration")
        problems = [((i, "time"), f"must be > the previous entry's time ({value[i - 1].time:g} "
                     f"s), got {sp.time:g}")
                    for i, sp in enumerate(value) if i and not sp.time > value[i - 1].time]
        if duration is not None:
            problems += [((i, "time"), f"must be <= simulation.duration ({duration:g} s), got "
                          f"{sp.time:g}") for i, sp in enumerate(value) if sp.time > duration]
        if problems:
            _fail(problems)
        return value


StateName = Literal["cart", "theta1", "theta2", "cart_velocity", "theta1_rate", "theta2_rate"]
#: Seeds of the noise: numpy's generators take any non-negative integer; 2^63 keeps it an int64.
Seed = _between(0, 2**63 - 1, kind=int)


class Measurement(_Model):
    """What the controllers see: measured states, their noise and the estimator.

    The default (every state measured, no noise, ``true_state``) is full-state feedback on the
    true state, as without this section.
    """

    states: tuple[StateName, ...] = Field(
        STATE_NAMES, min_length=1, description="measured state components, unique (default all)")
    noise: NoiseValues = Field(
        NoiseValues(), description="standard deviation of the Gaussian noise on each measured "
        "component (m, rad, m/s, rad/s, or deg with _deg keys), >= 0; not given: 0")
    seed: Seed = Field(0, description="seed of the noise (the same draws for every controller)")
    estimator: Literal["true_state", "kalman"] = Field(
        "true_state", description="true_state: the controllers get the true state (the "
        "measurements are not used); kalman: a steady-state Kalman filter on the design model")
    process_noise: _between(0.0, 1e6, open_low=True) = Field(
        1.0, description="Kalman design: standard deviation (N) of a force noise on the cart, "
        "per sample, that stands for everything the model misses; > 0, <= 1e6")

    @field_validator("states")
    @classmethod
    def _check_unique_states(cls, value):
        problems = [((i,), f"duplicate state {name!r}")
                    for i, name in enumerate(value) if name in value[:i]]
        if problems:
            _fail(problems)
        return value

    @model_validator(mode="after")
    def _check_noise(self):
        problems = []
        std = self.noise.si()
        for key in self.noise.given():
            name = DEGREE_KEYS.get(key, key)
            if name not in self.states:
                problems.append((("noise", key), f"{name} is not measured (measurement.states)"))
        if self.estimator == "kalman":
            for i, name in enumerate(self.states):
                if not std.get(_STATE_INDEX[name], 0.0) > 0:
                    problems.append((("states", i), f"the Kalman filter needs a noise > 0 on "
                                     f"each measured state (its covariance); give noise.{name}"))
        if problems:
            _fail(problems)
        return self

    def measured_indices(self) -> tuple[int, ...]:
        """Indices of the measured components in the state, in the order of ``states``."""
        return tuple(_STATE_INDEX[name] for name in self.states)

    def noise_std(self) -> np.ndarray:
        """Standard deviations of the measured components, SI/radians, shape (m,)."""
        std = self.noise.si()
        return np.array([std.get(i, 0.0) for i in self.measured_indices()])


class TruePlant(_Model):
    """The simulated plant where it differs from ``plant`` (the controllers' design model).

    Each field not given is the ``plant`` value.
    """

    cart_mass: Mass | None = Field(None, description="cart mass m (kg), 0.001..1000")
    link1_mass: Mass | None = Field(None, description="lower link mass m1 (kg), 0.001..1000")
    link2_mass: Mass | None = Field(None, description="upper link mass m2 (kg), 0.001..1000")
    link1_length: Length | None = Field(None, description="lower link length L1 (m), 0.01..100")
    link2_length: Length | None = Field(None, description="upper link length L2 (m), 0.01..100")
    cart_friction: Damping | None = Field(None, description="cart friction v1 (N s/m), 0..1000")
    link1_damping: Damping | None = Field(
        None, description="damping at the cart pivot v2 (N m s/rad), 0..1000")
    link2_damping: Damping | None = Field(
        None, description="damping at the joint between the links v3 (N m s/rad), 0..1000")
    gravity: Gravity | None = Field(None, description="g (m/s^2), 0.01..100")
    damping: Literal["absolute", "relative"] | None = Field(
        None, description="absolute or relative link damping")

    def given(self) -> dict:
        """The fields given, by name."""
        return {k: v for k in type(self).model_fields if (v := getattr(self, k)) is not None}


ControllerName = Literal["lqr", "mpc", "empc"]


class Scenario(_Model):
    """One study: plant, weights, MPC, partition, simulation and controllers to compare.

    Fields hold the values as written (``_deg`` keys in degrees); use the methods for SI/radian
    arrays. Build it with :func:`load_scenario` or :func:`parse_scenario`, which also record the
    source file and the line of every key (:meth:`line_of`).
    """

    name: Annotated[Text, Field(pattern=r"^[A-Za-z0-9_.-]+$")] = Field(
        description="scenario name: letters, digits, '_', '.', '-'"
    )
    description: Text = Field("", description="free text")
    plant: Plant = Field(Plant(), description="plant parameters (study Table 1)")
    sample_time: SampleTime = Field(
        0.005, description="sample time Ts (s), 1e-5..1, and at most 2 / lambda (the plant's "
        "fastest unstable eigenvalue)")
    weights: Weights = Field(Weights(), description="stage weights Q, R")
    mpc: MPC = Field(MPC(), description="MPC formulation")
    regions: Regions = Field(Regions(), description="explicit partition")
    simulation: Simulation = Field(Simulation(), description="closed-loop simulation")
    true_plant: TruePlant | None = Field(
        None, description="the simulated plant where it differs from plant (model mismatch); "
        "the controllers are designed on plant")
    measurement: Measurement = Field(
        Measurement(), description="measured states, noise and estimator (default: the true "
        "state)")
    controllers: tuple[ControllerName, ...] = Field(
        ("lqr", "mpc", "empc"), min_length=1, description="controllers to run, unique"
    )
    expectations: tuple[Text, ...] = Field(
        (),
        description="checks on the metrics, 'OPERAND OP OPERAND' with operands CONTROLLER.METRIC "
        "(controllers of this scenario, or verify), numbers or true/false and OP one of "
        "< <= == >= > (e.g. 'empc.cart_peak_m <= lqr.cart_peak_m')",
    )

    _source: str = PrivateAttr("<python>")
    _lines: dict = PrivateAttr(default_factory=dict)

    @field_validator("controllers")
    @classmethod
    def _check_unique(cls, value):
        problems = [
            ((i,), f"duplicate controller {name!r}")
            for i, name in enumerate(value)
            if name in value[:i]
        ]
        if problems:
            _fail(problems)
        return value

    @field_validator("expectations")
    @classmethod
    def _check_expectations(cls, value, info: ValidationInfo):
        from dipctl.expectations import ExpectationSyntaxError, check_expectation

        controllers = info.data.get("controllers")  # None when they are invalid themselves
        problems = []
        for i, text in enumerate(value):
            try:
                check_expectation(text, controllers)
            except ExpectationSyntaxError as exc:
                problems.append(((i,), f"{exc} (in {text!r})"))
        if problems:
            _fail(problems)
        return value

    @model_validator(mode="after")
    def _check_duration(self):
        if self.simulation.duration < self.sample_time:
            _fail([(("simulation", "duration"),
                    f"must be >= sample_time ({self.sample_time:g} s), "
                    f"got {self.simulation.duration:g}")])
        return self

    @model_validator(mode="after")
    def _check_computable(self):
        # Sizes and conditioning estimated before any work starts, so that a scenario that
        # validates also runs (rather than failing an hour in, or in a message naming no field).
        problems = []
        Ts, sim = self.sample_time, self.simulation
        samples = sim.duration / Ts
        if samples > MAX_SAMPLES:
            problems.append((("simulation", "duration"),
                             f"{sim.duration:g} s at sample_time {Ts:g} s is {samples:.3g} "
                             f"samples ({_size(samples * 6 * 8)} of trajectory); at most "
                             f"{MAX_SAMPLES} samples"))
        elif samples * sim.substeps > MAX_RK4_STEPS:
            problems.append((("simulation", "substeps"),
                             f"{sim.substeps} per sample over {samples:.0f} samples is "
                             f"{samples * sim.substeps:.3g} RK4 steps (~20 us each); at most "
                             f"{MAX_RK4_STEPS:.0e}"))
        rows = self.constraint_rows()
        nz = self.mpc.control_horizon + (self.mpc.cart_bounds is not None
                                         and self.mpc.cart_constraint == "soft")
        where = ("mpc", "cart_bound_steps" if self.mpc.cart_bounds else "horizon")
        if rows > MAX_ROWS:
            problems.append((where, f"the condensed QP would have {rows} constraint rows (2 per "
                             f"bounded input or cart step); at most {MAX_ROWS}: bound fewer "
                             "steps (cart_bound_steps) or shorten the horizon"))
        elif rows * (nz + self.parameter_count()) > MAX_QP_SIZE:
            n_theta = self.parameter_count()
            problems.append((where, f"the condensed QP would be {rows} rows x {nz} moves (+ "
                             f"{n_theta} parameters) = {rows * (nz + n_theta)} numbers; at most "
                             f"{MAX_QP_SIZE}: fewer bounded steps or fewer free moves "
                             "(control_horizon)"))
        lam = self.unstable_eigenvalue()
        if lam * Ts > MAX_LAMBDA_TS:
            problems.append((("sample_time",),
                             f"{Ts:g} s does not resolve the plant's fastest unstable mode "
                             f"(lambda = {lam:.3g} 1/s): lambda * sample_time is "
                             f"{lam * Ts:.3g}, at most {MAX_LAMBDA_TS:g}"))
        elif self.mpc.tail in ("hold", "zero") and lam * self.mpc.horizon * Ts > MAX_LAMBDA_PREVIEW:
            n_max = int(MAX_LAMBDA_PREVIEW / (lam * Ts))
            problems.append((("mpc", "horizon"),
                             f"with tail {self.mpc.tail} the predictions grow as exp(lambda N "
                             f"Ts) = exp({lam * self.mpc.horizon * Ts:.3g}) (lambda = "
                             f"{lam:.3g} 1/s), too ill-conditioned to solve in double "
                             f"precision; use at most N = {n_max}, or tail: lqr"))
        if not lam * Ts > MAX_LAMBDA_TS:  # (a sample time refused already explains the rest)
            problems += self._integration_problems()
        if problems:
            _fail(problems)
        return self

    @model_validator(mode="after")
    def _check_estimator(self):
        # The Kalman filter's Riccati equation has a stabilising solution only if every mode of
        # the design model that does not decay (|z| >= 1) shows in the measured states (PBH).
        meas = self.measurement
        if meas.estimator != "kalman" or not self.unstable_eigenvalue() * self.sample_time \
                <= MAX_LAMBDA_TS:
            return self
        from dipctl.plant import discretize, linearize

        A, _ = discretize(*linearize(self.plant_parameters()), self.sample_time)
        C = np.eye(len(STATE_NAMES))[list(meas.measured_indices())]
        for z in np.linalg.eigvals(A):
            if abs(z) >= 1.0 - 1e-9:
                pbh = np.vstack([z * np.eye(len(A)) - A, C])
                sv = np.linalg.svd(pbh, compute_uv=False)
                if sv[-1] <= 1e-9 * sv[0]:
                    _fail([(("measurement", "states"),
                            f"the design model's mode z = {z:.6g} does not show in the measured "
                            f"states {list(meas.states)}: no Kalman filter can estimate it; "
                            "measure more states (e.g. cart, theta1, theta2)")])
        return self

    def _integration_problems(self) -> list:
        """States and inputs the RK4 step (Ts / substeps) cannot follow without diverging."""
        from dipctl.plant import linearize

        sim = self.simulation
        h = self.sample_time / sim.substeps
        problems = []
        sets = [(("simulation", "initial_state"), sim.initial_state)]
        sets += [(("simulation", "disturbances", i, "set"), d.set)
                 for i, d in enumerate(sim.disturbances) if d.set is not None]
        for where, values in sets:
            for key, value in values.given().items():
                si = math.radians(value) if key in DEGREE_KEYS else value
                if DEGREE_KEYS.get(key, key).endswith("_rate") and abs(si) * h > MAX_TURN_PER_STEP:
                    problems.append(((*where, key),
                                     f"{value:g} turns the link by {abs(si) * h:.3g} rad in one "
                                     f"RK4 step of {h:g} s (at most {MAX_TURN_PER_STEP:g}): "
                                     "raise simulation.substeps or give a smaller rate"))
        from dipctl.plant import mass_matrix

        u_max = max(abs(v) for v in self.mpc.input_bounds)
        # The largest disturbance force and couples that can act at once (they add).
        pushes = [d for d in sim.disturbances if d.set is None]
        push_force = sum(abs(d.force or 0.0) for d in pushes)
        push_torque = [sum(abs(getattr(d.torque, j) or 0.0) for d in pushes if d.torque)
                       for j in ("theta1", "theta2")]
        plants = [((), self.plant_parameters())]
        if self.true_plant is not None:
            plants.append((("true_plant",), self.true_plant_parameters()))
        for where, params in plants:
            with np.errstate(all="ignore"):
                _, Bc = linearize(params)
                d1_inv = np.linalg.inv(mass_matrix(np.zeros(3), params))
            what = "" if not where else " of the true plant"
            kick = float(np.abs(Bc[4:6]).max()) * u_max * h * h
            if not kick <= MAX_KICK_PER_STEP:
                problems.append((where or ("mpc", "input_bounds"),
                                 f"the full input ({u_max:g} N) turns a link{what} by {kick:.3g} "
                                 f"rad in one RK4 step of {h:g} s (at most "
                                 f"{MAX_KICK_PER_STEP:g}): the simulation would diverge; narrow "
                                 "the bounds or raise simulation.substeps"))
            # The input and the pushes together: the angle one RK4 step adds to a link.
            gen = np.array([u_max + push_force, *push_torque])
            push_kick = float((np.abs(d1_inv[1:]) @ gen).max()) * h * h if pushes else 0.0
            if kick <= MAX_KICK_PER_STEP and not push_kick <= MAX_KICK_PER_STEP:
                problems.append((("simulation", "disturbances"),
                                 f"the input and the pushes together turn a link{what} by "
                                 f"{push_kick:.3g} rad in one RK4 step of {h:g} s (at most "
                                 f"{MAX_KICK_PER_STEP:g}): the simulation would diverge; give "
                                 "smaller forces or couples, or raise simulation.substeps"))
        return problems

    def constraint_rows(self) -> int:
        """Rows of the condensed QP's constraints, counted as :func:`dipctl.design.mpc_problem`
        builds them (before building it)."""
        mpc = self.mpc
        rows = 2 * mpc.control_horizon
        if mpc.tail_input_bounds and mpc.tail == "lqr":
            rows += 2 * (mpc.horizon - mpc.control_horizon)
        if mpc.cart_bounds is not None:
            rows += 2 * (mpc.cart_bound_steps or mpc.horizon)
            rows += mpc.cart_constraint == "soft"
        if mpc.input_rate_bound is not None:
            rows += 2 * mpc.control_horizon
        return rows

    def unstable_eigenvalue(self) -> float:
        """The largest real part of the linearised plant's eigenvalues (1/s), at least 0."""
        from dipctl.plant import linearize

        with np.errstate(all="ignore"):
            Ac, _ = linearize(self.plant_parameters())
            lam = np.linalg.eigvals(Ac).real.max() if np.isfinite(Ac).all() else np.inf
        return max(0.0, float(lam))

    @property
    def source(self) -> str:
        """The file this scenario was read from (``"<python>"`` if built in code)."""
        return self._source

    def parsed_expectations(self) -> list:
        """The expectations, parsed (see :mod:`dipctl.expectations`).

        Returns
        -------
        list of dipctl.expectations.Expectation
        """
        from dipctl.expectations import check_expectation

        return [check_expectation(text, self.controllers) for text in self.expectations]

    def plant_parameters(self) -> PlantParameters:
        """The plant parameters as the dataclass the dynamics use (the design model)."""
        return PlantParameters(**self.plant.model_dump())

    def true_plant_parameters(self) -> PlantParameters:
        """The simulated plant: ``plant`` with the fields ``true_plant`` gives replaced."""
        if self.true_plant is None:
            return self.plant_parameters()
        return PlantParameters(**{**self.plant.model_dump(), **self.true_plant.given()})

    def disturbance_loads(self) -> tuple:
        """The force and torque disturbances as :class:`dipctl.plant.ExternalLoad`, by start.

        Returns
        -------
        tuple of ExternalLoad
            ``start = time``, ``end = time + duration`` (s), force (N), couples (N m).
        """
        from dipctl.plant import ExternalLoad

        loads = []
        for d in self.simulation.disturbances:
            if d.set is not None:
                continue
            torque = d.torque or LinkTorques()
            loads.append(ExternalLoad(start=float(d.time), end=float(d.time + d.duration),
                                      force=float(d.force or 0.0),
                                      torque1=float(torque.theta1 or 0.0),
                                      torque2=float(torque.theta2 or 0.0)))
        return tuple(sorted(loads, key=lambda load: load.start))

    def last_disturbance_time(self) -> float:
        """When the last disturbance (a reset, or the start of a push) happens, s; 0 if none.

        The metrics' peaks and settling times are taken from then on.
        """
        return max((float(d.time) for d in self.simulation.disturbances), default=0.0)

    def weight_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """Stage weights.

        Returns
        -------
        Q : ndarray, shape (6, 6)
        R : ndarray, shape (1, 1)
        """
        return self.weights.matrices()

    def initial_state(self) -> np.ndarray:
        """The initial state, shape (6,), SI/radians; components not given are 0."""
        x0 = np.zeros(len(STATE_NAMES))
        for index, value in self.simulation.initial_state.si().items():
            x0[index] = value
        return x0

    def disturbance_events(self) -> list[tuple[float, dict[int, float]]]:
        """The state resets (``{time, set}`` disturbances) as ``(time, {state index: value})``,
        sorted by time (stable). Values are SI/radians. The pushes: :meth:`disturbance_loads`.
        """
        events = [(float(d.time), d.set.si()) for d in self.simulation.disturbances
                  if d.set is not None]
        return sorted(events, key=lambda event: event[0])

    def box_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper corners of the partition's state box, SI/radians, shape (6,) each."""
        return self.regions.box.bounds()

    def setpoint_schedule(self, t) -> np.ndarray:
        """The cart setpoint (m) at times ``t`` (s), shape of ``t``: the last entry of
        ``simulation.setpoints`` due by then (1e-9 s early counts, as for disturbances), 0
        before the first."""
        t = np.asarray(t, float)
        out = np.zeros(t.shape)
        for sp in self.simulation.setpoints:
            out[t >= sp.time - 1e-9] = sp.cart
        return out

    def tracks_setpoints(self) -> bool:
        """Whether the scenario has a setpoint schedule (a nonzero setpoint at some time)."""
        return any(sp.cart != 0 for sp in self.simulation.setpoints)

    def parameter_count(self) -> int:
        """Dimension of the QP's parameter: the 6 states, + 1 for the setpoint (setpoints and a
        cart bound), + 1 for the previous input (a rate limit); see
        :meth:`dipctl.design.MPCProblem.parameter`."""
        return (6 + (self.tracks_setpoints() and self.mpc.cart_bounds is not None)
                + (self.mpc.input_rate_bound is not None))

    def setpoint_range(self) -> tuple[float, float]:
        """``regions.box.setpoint``, default the cart bound range (m)."""
        box = self.regions.box.setpoint or self.mpc.cart_bounds
        return float(box[0]), float(box[1])

    def previous_input_range(self) -> tuple[float, float]:
        """``regions.box.previous_input``, default the input bounds (N)."""
        box = self.regions.box.previous_input or self.mpc.input_bounds
        return float(box[0]), float(box[1])

    def input_bounds(self) -> tuple[float, float]:
        """``(lower, upper)`` input bounds in N."""
        lower, upper = self.mpc.input_bounds
        return float(lower), float(upper)

    def line_of(self, path: tuple, exact: bool = False) -> int | None:
        """The YAML line of a field path, for messages about this scenario.

        Parameters
        ----------
        path : tuple
            Keys and indices, e.g. ``("mpc", "cart_bounds")``.
        exact : bool
            If true, ``None`` unless the path itself is in the file; otherwise the line of its
            nearest ancestor that is (the top of the file for a section left to its default).

        Returns
        -------
        int or None
            ``None`` for a scenario not read from YAML.
        """
        return YamlDocument(self._source, None, self._lines).line_of(path, exact)

    def problem(self, path: tuple, reason: str) -> str:
        """Format a problem about a field of this scenario as ``FILE:LINE: field.path: reason``."""
        return format_problem(self._source, self.line_of(path), path, reason)


# --------------------------------------------------------------------------------------------
# Loading


def packaged_scenario_dir() -> Path:
    """The folder of the scenarios shipped with dipctl."""
    return Path(__file__).resolve().parent / "scenarios"


def packaged_scenarios() -> list[Path]:
    """The packaged scenario files, sorted by name."""
    return sorted(packaged_scenario_dir().glob("*.yaml"))


def resolve_scenario_path(arg: str | Path | None) -> Path:
    """Find a scenario file.

    Parameters
    ----------
    arg : str, Path or None
        ``None`` for the default packaged scenario (:data:`DEFAULT_SCENARIO`); an existing path;
        or the name of a packaged scenario, with or without ``.yaml`` (``"paper-case2"``).

    Returns
    -------
    Path

    Raises
    ------
    ScenarioError
        If ``arg`` is neither an existing path nor a packaged name.
    """
    if arg is None:
        return packaged_scenario_dir() / f"{DEFAULT_SCENARIO}.yaml"
    path = Path(arg)
    if path.exists():
        return path
    name = str(arg)
    if "/" not in name and "\\" not in name:
        packaged = packaged_scenario_dir() / (name if name.endswith(".yaml") else f"{name}.yaml")
        if packaged.is_file():
            return packaged
    names = ", ".join(p.stem for p in packaged_scenarios()) or "none"
    reason = f"not found: no such file, nor a packaged scenario (packaged: {names})"
    raise ScenarioError([format_problem(name, 0, "file", reason)])


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Read and validate a scenario file.

    Parameters
    ----------
    path : str, Path or None
        See :func:`resolve_scenario_path`.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        With every problem found, one line each.
    """
    file = resolve_scenario_path(path)
    try:
        text = file.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        reason = f"cannot read: not UTF-8 text ({exc.reason} at byte {exc.start})"
        raise ScenarioError([format_problem(file, 0, "file", reason)]) from None
    except OSError as exc:
        reason = f"cannot read: {exc.strerror or exc}"
        raise ScenarioError([format_problem(file, 0, "file", reason)]) from None
    return parse_scenario(text, source=str(file))


def parse_scenario(text: str, source: str = "<string>") -> Scenario:
    """Validate a scenario given as YAML text.

    Parameters
    ----------
    text : str
        The YAML text.
    source : str
        Name of the file, used in messages and kept as :attr:`Scenario.source`.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        With every problem found, one line each, sorted by line.
    """
    doc = read_yaml(text, source)
    if doc.data is None:
        reason = "the file is empty: a scenario needs at least `name`"
        raise ScenarioError([format_problem(source, 1, (), reason)])
    if not isinstance(doc.data, dict):
        reason = f"must be a mapping of keys (name, plant, ...), got {_describe(doc.data)}"
        raise ScenarioError([format_problem(source, doc.line_of(()), (), reason)])
    problems = list(doc.problems)
    try:
        scenario = Scenario.model_validate(doc.data)
    except ValidationError as exc:
        problems += _validation_problems(exc, doc)
        scenario = None
    if problems:
        problems.sort(key=lambda item: item[0])
        raise ScenarioError([text for _, text in problems])
    scenario._source = source
    scenario._lines = dict(doc.lines)
    return scenario


def scenario_json_schema() -> dict:
    """The JSON Schema of scenario files (as input: numbers or pairs where both are accepted)."""
    return Scenario.model_json_schema(mode="validation")


# --------------------------------------------------------------------------------------------
# Pydantic errors -> problems


def _describe(value: Any) -> str:
    """How a YAML value is named in a message."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, str):
        return f"the string {value!r}"
    if isinstance(value, float) and not math.isfinite(value):
        return ".nan" if math.isnan(value) else (".inf" if value > 0 else "-.inf")
    if _is_number(value):
        return repr(value)
    if isinstance(value, list | tuple):
        return f"a list of {len(value)} items"
    if isinstance(value, dict):
        return "a mapping"
    return type(value).__name__


def _looks_like_number(value: Any) -> bool:
    if not isinstance(value, str):
        return False
    try:
        float(value)
    except ValueError:
        return False
    return True


def _unwrap(annotation: Any) -> Any:
    """Strip ``Annotated`` and ``X | None`` from an annotation."""
    while True:
        origin = typing.get_origin(annotation)
        if origin is Annotated:
            annotation = typing.get_args(annotation)[0]
        elif origin in (typing.Union, types.UnionType):
            args = [a for a in typing.get_args(annotation) if a is not type(None)]
            if len(args) != 1:
                return annotation
            annotation = args[0]
        else:
            return annotation


def _allowed_keys(loc: tuple) -> list[str]:
    """The keys accepted by the mapping at ``loc`` (empty if unknown)."""
    annotation: Any = Scenario
    for part in loc:
        annotation = _unwrap(annotation)
        if isinstance(part, int):
            args = typing.get_args(annotation)
            annotation = args[0] if args else None
        elif isinstance(annotation, type) and issubclass(annotation, BaseModel):
            field = annotation.model_fields.get(part)
            annotation = field.annotation if field else None
        else:
            return []
    annotation = _unwrap(annotation)
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return list(annotation.model_fields)
    return []


def _reason(error: dict) -> str:
    """A readable reason for one pydantic error."""
    kind, value, loc = error["type"], error.get("input"), tuple(error["loc"])
    if kind == "extra_forbidden":
        allowed = _allowed_keys(loc[:-1])
        return "unknown key" + (f"; allowed keys: {', '.join(allowed)}" if allowed else "")
    if kind == "missing" and isinstance(loc[-1], int):
        return "item missing: a pair [lower, upper] is expected"
    if kind == "missing":
        return "required key is missing"
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        return f"must be a mapping (key: value), got {_describe(value)}"
    if kind == "string_pattern_mismatch" and loc == ("name",):
        return f"must use only letters, digits, '_', '.' and '-', got {_describe(value)}"
    if kind in ("tuple_type", "list_type"):
        return f"must be a list, got {_describe(value)}"
    if kind in ("too_long", "too_short"):
        ctx = error.get("ctx", {})
        limit = ctx.get("max_length") if kind == "too_long" else ctx.get("min_length")
        words = "at most" if kind == "too_long" else "at least"
        return f"must have {words} {limit} item(s), got {_describe(value)}"
    if kind == "finite_number":
        return f"must be a finite number, got {_describe(value)}"
    message = error["msg"]
    if message.startswith("Input should be "):
        message = "must be " + message[len("Input should be "):]
    if kind.startswith("dipctl"):
        return message
    message = f"{message}, got {_describe(value)}"
    if _looks_like_number(value):
        message += " (write numbers without quotes)"
    return message


def _validation_problems(exc: ValidationError, doc: YamlDocument) -> list[tuple[int, str]]:
    """Turn a pydantic ValidationError into (line, ``FILE:LINE: field.path: reason``) items."""
    problems = []
    for error in exc.errors(include_url=False):
        loc = tuple(error["loc"])
        if error["type"] == "dipctl":
            items = [((*loc, *sub), reason) for sub, reason in error["ctx"]["problems"]]
        else:
            items = [(loc, _reason(error))]
        for path, reason in items:
            line = doc.line_of(path) or 0
            problems.append((line, format_problem(doc.source, line, path, reason)))
    return problems
