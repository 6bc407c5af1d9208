"""Expectations: checks on a scenario's metrics that can gate a CI build.

A scenario may list expectations, each a comparison of two operands::

    expectations:
      - empc.cart_limit_held == true
      - empc.cart_peak_m <= 0.30
      - empc.cart_peak_m <= lqr.cart_peak_m
      - verify.max_du <= 1e-6

Grammar (a small tokenizer and parser; nothing is evaluated as Python)::

    expectation := operand OP operand [ "within" NUMBER ]      ("within" only with "==")
    operand     := CONTROLLER "." METRIC | NUMBER | "true" | "false"
    OP          := "<" | "<=" | "==" | ">=" | ">"
    CONTROLLER  := "lqr" | "mpc" | "empc" | "verify"
    NUMBER      := [+-] digits [. digits] [(e|E) [+-] digits]      (1, -2.5, .5, 1e-6)

At least one operand must be a metric. A controller must be one the scenario runs (``verify``,
the check of the explicit law against the online QP, is always allowed). Boolean metrics
(``stabilized``, ``cart_limit_held``, ``verify.ok``) compare only with ``==``, and only with a
boolean; numeric metrics only with numbers. An expectation on a metric that is undefined (null)
in the results fails, and says so. Timing metrics vary between runs; an expectation on one says
so in its message.

This module parses and evaluates; it runs nothing and prints nothing. :mod:`dipctl.scenario`
uses it to validate a file, :mod:`dipctl.compare` to evaluate the expectations of a run, and
:mod:`dipctl.console` to show them (so it imports none of those: no import circle).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

from dipctl.metrics import ESTIMATE_METRICS, METRIC_KEYS, TIMING_METRICS

__all__ = [
    "OPERATORS",
    "CONTROLLERS",
    "VERIFY",
    "VERIFY_METRICS",
    "Metric",
    "Constant",
    "Expectation",
    "ExpectationSyntaxError",
    "ExpectationResult",
    "parse_expectation",
    "check_expectation",
    "evaluate",
    "format_value",
]

OPERATORS = ("<", "<=", "==", ">=", ">")
CONTROLLERS = ("lqr", "mpc", "empc")
VERIFY = "verify"

#: Metrics of every controller's run (the estimate's errors are defined only with an estimator),
#: and the counters only some controllers have.
CONTROLLER_METRICS = tuple(METRIC_KEYS) + ESTIMATE_METRICS
EXTRA_METRICS = {"mpc": ("unsolved_steps", "infeasible_steps"),
                 "empc": ("outside_partition_steps", "infeasible_steps")}
#: The findings of :func:`dipctl.verify.verify_law` (plus the number of regions).
VERIFY_METRICS = (
    "ok", "max_du", "max_dz", "gaps", "overlaps", "active_set_mismatches",
    "infeasible_but_located", "reference_unsolved", "reference_max_kkt_residual", "states",
    "regions", "coverage", "closed_loop_coverage", "located_errors", "controller_mismatches",
    "controller_max_du", "fallback_states", "fallback_max_du", "feasible_states",
    "infeasible_states", "closed_loop_states", "locator_mismatches",
    "infeasible_soft_mismatches",
)
BOOLEAN_METRICS = {("*", "cart_limit_held"), ("*", "stabilized"), (VERIFY, "ok")}

_COMPARE = {
    "<": lambda a, b: a < b,
    "<=": lambda a, b: a <= b,
    "==": lambda a, b: a == b,
    ">=": lambda a, b: a >= b,
    ">": lambda a, b: a > b,
}
_NEGATION = {"<": ">=", "<=": ">", "==": "!=", ">=": "<", ">": "<="}


# --------------------------------------------------------------------------------------------
# Grammar


class ExpectationSyntaxError(ValueError):
    """An expectation that does not parse or does not fit the scenario (the reason is the text)."""


@dataclass(frozen=True)
class Metric:
    """An operand ``CONTROLLER.METRIC``."""

    controller: str
    name: str

    def __str__(self) -> str:
        return f"{self.controller}.{self.name}"

    @property
    def is_boolean(self) -> bool:
        key = ("*" if self.controller != VERIFY else VERIFY, self.name)
        return key in BOOLEAN_METRICS

    @property
    def is_timing(self) -> bool:
        return self.controller != VERIFY and self.name in TIMING_METRICS


@dataclass(frozen=True)
class Constant:
    """A number or boolean operand, with the text it was written as."""

    value: bool | int | float
    text: str

    def __str__(self) -> str:
        return self.text

    @property
    def is_boolean(self) -> bool:
        return isinstance(self.value, bool)


Operand = Metric | Constant


@dataclass(frozen=True)
class Expectation:
    """A parsed expectation ``left op right``."""

    left: Operand
    op: str
    right: Operand
    text: str
    within: float | None = None  # ``a == b within t``: |a - b| <= t

    def metrics(self) -> list[Metric]:
        """The metric operands, left first."""
        return [o for o in (self.left, self.right) if isinstance(o, Metric)]

    @property
    def is_timing(self) -> bool:
        return any(m.is_timing for m in self.metrics())

    def __str__(self) -> str:
        tail = "" if self.within is None else f" within {self.within:g}"
        return f"{self.left} {self.op} {self.right}{tail}"


_NUMBER = re.compile(r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?(?![\w.])")
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*(?![\w.])")
_OP = re.compile(r"<=|>=|==|!=|=<|=>|<|>|=")


def _tokens(text: str) -> list[tuple[str, str]]:
    """Split an expectation into (kind, text) tokens: number, name or op."""
    tokens = []
    pos = 0
    while True:
        while pos < len(text) and text[pos].isspace():
            pos += 1
        if pos == len(text):
            return tokens
        for kind, pattern in (("number", _NUMBER), ("name", _NAME), ("op", _OP)):
            m = pattern.match(text, pos)
            if m:
                tokens.append((kind, m.group()))
                pos = m.end()
                break
        else:
            bad = text[pos:].split()[0]
            raise ExpectationSyntaxError(
                f"unexpected {bad!r}: expected CONTROLLER.METRIC, a number, true/false or one "
                "of < <= == >= >")


def _operand(kind: str, value: str) -> Operand:
    if kind == "number":
        number = float(value)
        if not math.isfinite(number):
            raise ExpectationSyntaxError(f"{value!r} is not a finite number")
        is_int = re.fullmatch(r"[-+]?\d+", value) is not None
        return Constant(int(value) if is_int else number, value)
    if kind == "name":
        if value in ("true", "false"):
            return Constant(value == "true", value)
        if value in ("True", "False", "yes", "no", "TRUE", "FALSE"):
            raise ExpectationSyntaxError(f"write booleans as true or false, not {value!r}")
        parts = value.split(".")
        if len(parts) != 2:
            raise ExpectationSyntaxError(
                f"{value!r} is not an operand: expected CONTROLLER.METRIC (e.g. empc.u_peak), "
                "a number or true/false")
        return Metric(parts[0], parts[1])
    raise ExpectationSyntaxError(f"unexpected {value!r}: expected CONTROLLER.METRIC, a number "
                                 "or true/false")


def parse_expectation(text: str) -> Expectation:
    """Parse ``OPERAND OP OPERAND`` (syntax only; see :func:`check_expectation`).

    Parameters
    ----------
    text : str

    Returns
    -------
    Expectation

    Raises
    ------
    ExpectationSyntaxError
        With a reason that names what is wrong.
    """
    if not isinstance(text, str) or not text.strip():
        raise ExpectationSyntaxError("empty expectation: write e.g. 'empc.cart_peak_m <= 0.3'")
    tokens = _tokens(text)
    ops = "< <= == >= >"
    for kind, value in tokens:
        if kind == "op" and value not in OPERATORS:
            hint = {"=": "==", "=<": "<=", "=>": ">="}.get(value)
            extra = f"; did you mean {hint!r}?" if hint else ""
            raise ExpectationSyntaxError(f"unknown operator {value!r} (use one of {ops}){extra}")
    op_positions = [i for i, (kind, _) in enumerate(tokens) if kind == "op"]
    if not op_positions:
        raise ExpectationSyntaxError(
            f"no comparison operator: expected OPERAND OP OPERAND with OP one of {ops}")
    if len(op_positions) > 1:
        raise ExpectationSyntaxError("more than one comparison operator: write one comparison "
                                     "per expectation")
    i = op_positions[0]
    if i == 0:
        raise ExpectationSyntaxError(f"missing left operand before {tokens[0][1]!r}")
    if i == len(tokens) - 1:
        raise ExpectationSyntaxError(f"missing right operand after {tokens[i][1]!r}")
    if i > 1:
        raise ExpectationSyntaxError(
            f"unexpected {tokens[1][1]!r} after the left operand {tokens[0][1]!r}")
    within = None
    if (len(tokens) == 5 and tokens[3] == ("name", "within") and tokens[4][0] == "number"
            and tokens[1][1] == "=="):
        within = float(tokens[4][1])
        if not (math.isfinite(within) and within >= 0):
            raise ExpectationSyntaxError(f"'within {tokens[4][1]}' must be a number >= 0")
        tokens = tokens[:3]
    if len(tokens) > 3:
        raise ExpectationSyntaxError(f"unexpected trailing {' '.join(v for _, v in tokens[3:])!r}"
                                     " after the right operand ('within TOL' follows '==' only)")
    left = _operand(*tokens[0])
    right = _operand(*tokens[2])
    return Expectation(left, tokens[1][1], right, " ".join(text.split()), within)


def _known_metrics(controller: str) -> tuple[str, ...]:
    if controller == VERIFY:
        return VERIFY_METRICS
    return CONTROLLER_METRICS + EXTRA_METRICS.get(controller, ())


def check_expectation(text: str, controllers) -> Expectation:
    """Parse an expectation and check it against a scenario's controllers and the metrics.

    Parameters
    ----------
    text : str
    controllers : sequence of str, or None
        The scenario's controllers; ``None`` skips the controller check (they are invalid).

    Returns
    -------
    Expectation

    Raises
    ------
    ExpectationSyntaxError
        Unknown controller or metric, no metric at all, or mismatched types.
    """
    exp = parse_expectation(text)
    metrics = exp.metrics()
    if not metrics:
        raise ExpectationSyntaxError("compares two constants: at least one side must be "
                                     "CONTROLLER.METRIC")
    for m in metrics:
        if m.controller != VERIFY and m.controller not in CONTROLLERS:
            raise ExpectationSyntaxError(
                f"unknown controller {m.controller!r} in {m}: expected one of "
                f"{', '.join((*CONTROLLERS, VERIFY))}")
        if controllers is not None and m.controller != VERIFY and m.controller not in controllers:
            raise ExpectationSyntaxError(
                f"controller {m.controller!r} is not run by this scenario (controllers: "
                f"{', '.join(controllers)})")
        known = _known_metrics(m.controller)
        if m.name not in known:
            raise ExpectationSyntaxError(
                f"unknown metric {m.name!r} of {m.controller}: expected one of {', '.join(known)}")
    left_bool, right_bool = exp.left.is_boolean, exp.right.is_boolean
    if left_bool != right_bool:
        raise ExpectationSyntaxError(
            "compares a boolean with a number")
    if left_bool and exp.op != "==":
        raise ExpectationSyntaxError(f"booleans compare only with '==', not {exp.op!r}")
    if left_bool and exp.within is not None:
        raise ExpectationSyntaxError("'within' compares numbers, not booleans")
    return exp


# --------------------------------------------------------------------------------------------
# Evaluation


@dataclass(frozen=True)
class ExpectationResult:
    """The outcome of one expectation on one scenario's results.

    Attributes
    ----------
    expectation : Expectation
    ok : bool
    left, right : bool, int, float or None
        The values of the operands (None: undefined).
    message : str
        What was found, with the numbers.
    line : int or None
        Line of the expectation in the scenario file.
    """

    expectation: Expectation
    ok: bool
    left: Any
    right: Any
    message: str
    line: int | None = None

    @property
    def found(self):
        """The value of the first metric operand."""
        return self.left if isinstance(self.expectation.left, Metric) else self.right

    @property
    def bound(self):
        """The value of the other operand."""
        return self.right if isinstance(self.expectation.left, Metric) else self.left

    def document(self) -> dict:
        """JSON-ready form."""
        return {
            "expectation": self.expectation.text,
            "ok": bool(self.ok),
            "found": self.found,
            "bound": self.bound,
            "left": self.left,
            "right": self.right,
            "timing": self.expectation.is_timing,
            "message": self.message,
            "line": self.line,
        }


def format_value(value) -> str:
    """A value in messages: true/false, integers as is, floats with 6 significant digits."""
    if value is None:
        return "undefined"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    return f"{float(value):.6g}"


def _value(operand: Operand, results: dict, verify: dict | None):
    if isinstance(operand, Constant):
        return operand.value
    source = verify if operand.controller == VERIFY else results.get(operand.controller)
    if source is None:
        return None
    value = source.get(operand.name)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def evaluate(exp: Expectation, results: dict[str, dict], verify: dict | None = None,
             line: int | None = None) -> ExpectationResult:
    """Evaluate an expectation.

    Parameters
    ----------
    exp : Expectation
    results : dict
        Controller name -> metrics dict.
    verify : dict, optional
        The ``verify`` findings (see :data:`VERIFY_METRICS`).
    line : int, optional
        The expectation's line in the file (kept in the result).

    Returns
    -------
    ExpectationResult
        Fails when an operand is undefined (null or not run), with a message saying so.
    """
    left = _value(exp.left, results, verify)
    right = _value(exp.right, results, verify)
    undefined = [str(o) for o, v in ((exp.left, left), (exp.right, right))
                 if isinstance(o, Metric) and v is None]
    timing = (" (timing metric: it varies between runs and machines, so this check may not "
              "be reproducible)") if exp.is_timing else ""
    if undefined:
        what = " and ".join(undefined)
        message = (f"{exp.text}: failed: {what} {'was' if len(undefined) == 1 else 'were'} "
                   "undefined (null)" + timing)
        return ExpectationResult(exp, False, left, right, message, line)
    ok = bool(_COMPARE[exp.op](left, right) if exp.within is None
              else abs(left - right) <= exp.within)
    a, b = format_value(left), format_value(right)
    if a == b and left != right:
        a, b = repr(left), repr(right)
    shown = f"{exp.left} = {a}" if isinstance(exp.left, Metric) else a
    shown_right = f"{exp.right} = {b}" if isinstance(exp.right, Metric) else b
    if ok:
        message = f"{exp.text}: ok: {shown} {exp.op} {shown_right}" + timing
    else:
        message = f"{exp.text}: failed: {shown} {_NEGATION[exp.op]} {shown_right}" + (
            "" if exp.within is None else f" within {exp.within:g}") + timing
    return ExpectationResult(exp, ok, left, right, message, line)
