"""Uncertain plants: transfer functions whose coefficients depend on named uncertain parameters.

Two forms: coefficient *expressions* (``num = ["k*a"]``, ``den = ["1", "a", "0"]``), parsed
safely into an arithmetic tree (numbers, parameter names, ``+ - * / **`` and unary minus; nothing
else, never ``eval``), or a Python *callable* ``params -> TransferFunction``. Either way the plant
is evaluated for a whole batch of parameter samples in one vectorised call.

Importing this module imports no JAX: an expression plant is parsed and checked in NumPy (its
coefficients at the nominal parameters and at the box's corners, float64), so a config is
validated without JAX; JAX is imported when a plant is first evaluated (:meth:`UncertainPlant.tf`).
"""
from __future__ import annotations

import ast
import math
import operator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from qftjax.errors import QFTInputError
from qftjax.linear.kernels import check_coefficients, check_delay, require_proper
from qftjax.uncertainty import ParameterBox

if TYPE_CHECKING:
    from qftjax.linear.tf import TransferFunction

_BINOPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
           ast.Div: operator.truediv, ast.Pow: operator.pow}
_UNOPS = {ast.USub: operator.neg, ast.UAdd: operator.pos}
# pathological input is refused before or right after parsing, never evaluated
MAX_EXPRESSION_CHARS = 1000
MAX_EXPRESSION_NODES = 400
MAX_EXPRESSION_DEPTH = 40


@dataclass(frozen=True)
class Expression:
    """A parsed arithmetic expression in named parameters."""

    text: str
    tree: ast.AST = field(repr=False)
    names: frozenset[str]

    def __call__(self, params: dict):
        with np.errstate(all="ignore"):          # overflow gives inf, refused by the caller's checks
            return _eval(self.tree, params)


def parse_expression(text, allowed_names, field_name: str = "expression") -> Expression:
    """Parse ``text`` (or a number) into an :class:`Expression`; reject anything but arithmetic."""
    if isinstance(text, bool):
        raise QFTInputError(field_name, text, "a number or an arithmetic expression string")
    if isinstance(text, (int, float)):
        try:
            value = float(text)             # an integer beyond the float range overflows here
        except OverflowError:
            value = math.inf
        if not math.isfinite(value):
            raise QFTInputError(field_name, text, "coefficients must be finite")
        text = repr(value)
    if not isinstance(text, str) or not text.strip():
        raise QFTInputError(field_name, text, "a number or an arithmetic expression string")
    if len(text) > MAX_EXPRESSION_CHARS:
        raise QFTInputError(field_name, text, f"an expression of at most {MAX_EXPRESSION_CHARS} characters "
                            f"(this one has {len(text)})")
    try:
        tree = ast.parse(text.strip(), mode="eval").body
    except SyntaxError as exc:
        raise QFTInputError(field_name, text, f"not a valid arithmetic expression ({exc.msg})") from None
    except (ValueError, RecursionError, MemoryError):       # null bytes, nesting the parser refuses
        raise QFTInputError(field_name, text, "not a valid arithmetic expression (nested too deeply "
                            "or not text)") from None
    _check_size(tree, text, field_name)
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Name):
            if node.id not in allowed_names:
                raise QFTInputError(field_name, text, f"unknown parameter {node.id!r}; known: {sorted(allowed_names)}")
            names.add(node.id)
        elif isinstance(node, ast.Constant):
            if not isinstance(node.value, (int, float)) or isinstance(node.value, bool):
                raise QFTInputError(field_name, text, f"only numeric constants are allowed, not {node.value!r}")
            try:
                finite = np.isfinite(float(node.value))
            except OverflowError:
                finite = False
            if not finite:
                raise QFTInputError(field_name, text, "numeric constants must be finite")
        elif isinstance(node, ast.BinOp):
            if type(node.op) not in _BINOPS:
                raise QFTInputError(field_name, text, "allowed operators: + - * / ** and unary -")
        elif isinstance(node, ast.UnaryOp):
            if type(node.op) not in _UNOPS:
                raise QFTInputError(field_name, text, "allowed operators: + - * / ** and unary -")
        elif isinstance(node, (ast.operator, ast.unaryop, ast.Load)):
            continue
        else:
            raise QFTInputError(field_name, text, f"{type(node).__name__} is not allowed: use numbers, "
                                "parameter names, + - * / ** and parentheses only")
    return Expression(text, tree, frozenset(names))


def _check_size(tree, text, field_name: str) -> None:
    """Refuse trees with too many nodes or too deep (iteratively: no recursion on user input)."""
    stack, count = [(tree, 1)], 0
    while stack:
        node, depth = stack.pop()
        count += 1
        if count > MAX_EXPRESSION_NODES or depth > MAX_EXPRESSION_DEPTH:
            raise QFTInputError(field_name, text, f"an expression of at most {MAX_EXPRESSION_NODES} terms "
                                f"nested at most {MAX_EXPRESSION_DEPTH} deep")
        stack.extend((c, depth + 1) for c in ast.iter_child_nodes(node))


def _eval(node, params):
    if isinstance(node, ast.Constant):
        return np.float64(node.value)
    if isinstance(node, ast.Name):
        return params[node.id]
    if isinstance(node, ast.BinOp):
        return _BINOPS[type(node.op)](_eval(node.left, params), _eval(node.right, params))
    if isinstance(node, ast.UnaryOp):
        return _UNOPS[type(node.op)](_eval(node.operand, params))
    raise AssertionError("unreachable: parse_expression validated the tree")


@dataclass(frozen=True)
class UncertainPlant:
    """A SISO plant family over a :class:`ParameterBox`.

    ``radius`` is an optional multiplicative unstructured uncertainty: P·(1 + Δ), |Δ(jω)| <= radius
    (a constant or a :class:`TransferFunction` magnitude weight).
    """

    box: ParameterBox
    fn: Callable[[dict], TransferFunction] = field(repr=False)
    description: str = "callable"
    radius: float | TransferFunction = 0.0
    # what ``fn`` computes, independent of the box (None: only ``fn`` itself says): plants of equal
    # key evaluate alike, so compiled evaluations (worst-case search, verifier) can serve them all
    fn_key: tuple | None = field(default=None, compare=False, repr=False)
    # ``fn`` in NumPy (expression plants; None for a callable): params -> (num, den, delay) float64
    # arrays, what the checks evaluate (no JAX)
    np_fn: Callable[[dict], tuple] | None = field(default=None, compare=False, repr=False)

    def evaluation_key(self) -> tuple:
        """Hashable: equal for plants whose ``tf`` computes the same function of the parameters
        (expression plants with the same expressions and parameter names; a callable plant: its
        function object)."""
        return self.fn_key if self.fn_key is not None else ("callable", id(self.fn))

    @classmethod
    def from_expressions(cls, num, den, box: ParameterBox, delay=0.0, radius=0.0,
                         field_name: str = "plant") -> "UncertainPlant":
        names = set(box.names)
        if not isinstance(num, (list, tuple)) or not num:
            raise QFTInputError(f"{field_name}.num", num, "a non-empty list of coefficients (descending powers)")
        if not isinstance(den, (list, tuple)) or not den:
            raise QFTInputError(f"{field_name}.den", den, "a non-empty list of coefficients (descending powers)")
        num_e = [parse_expression(c, names, f"{field_name}.num[{i}]") for i, c in enumerate(num)]
        den_e = [parse_expression(c, names, f"{field_name}.den[{i}]") for i, c in enumerate(den)]
        delay_e = parse_expression(delay, names, f"{field_name}.delay")
        nominal = {k: np.float64(v) for k, v in box.nominal_dict().items()}
        for key, exprs in (("num", num_e), ("den", den_e), ("delay", [delay_e])):
            for i, e in enumerate(exprs):
                v = e(nominal)
                if not np.isfinite(v):
                    f = f"{field_name}.{key}" + ("" if key == "delay" else f"[{i}]")
                    raise QFTInputError(f, e.text, f"an expression finite at the nominal parameters "
                                        f"({', '.join(f'{k}={x:g}' for k, x in nominal.items())}); it gives {v}")

        def fn(p):
            import jax.numpy as jnp

            from qftjax.linear.tf import TransferFunction
            ref = p[box.names[0]]
            one = jnp.ones_like(jnp.asarray(ref, dtype=float))
            nn = jnp.stack([e(p) * one for e in num_e], axis=-1)
            dd = jnp.stack([e(p) * one for e in den_e], axis=-1)
            return TransferFunction(nn, dd, delay_e(p) * one)

        def np_fn(p):
            p = {k: np.asarray(v, dtype=float) for k, v in p.items()}
            one = np.ones_like(p[box.names[0]])
            return (np.stack([e(p) * one for e in num_e], axis=-1),
                    np.stack([e(p) * one for e in den_e], axis=-1), delay_e(p) * one)

        plant = cls(box, fn, f"num={list(num)}, den={list(den)}, delay={delay}", radius,
                    ("expressions", tuple(e.text for e in num_e), tuple(e.text for e in den_e), delay_e.text,
                     tuple(box.names)), np_fn)
        plant._validate(field_name)
        return plant

    @classmethod
    def from_callable(cls, fn: Callable[[dict], TransferFunction], box: ParameterBox, radius=0.0,
                      description: str = "callable") -> "UncertainPlant":
        plant = cls(box, fn, description, radius)
        plant._validate("plant")
        return plant

    def _coefficients(self, params: dict) -> tuple:
        """(num, den, delay) NumPy arrays at ``params`` after the TransferFunction's own checks:
        evaluated in NumPy for an expression plant, through ``tf`` (JAX) for a callable."""
        if self.np_fn is None:
            t = self.tf(params)
            return np.asarray(t.num), np.asarray(t.den), np.asarray(t.delay)
        num, den, delay = self.np_fn(params)
        check_coefficients(num, den)
        check_delay(delay)
        return num, den, delay

    def _validate(self, field_name: str):
        if isinstance(self.radius, (int, float)) and not (np.isfinite(self.radius) and self.radius >= 0):
            raise QFTInputError(f"{field_name}.uncertainty_radius", self.radius, "a finite number >= 0")
        try:
            num, den, delay = self._coefficients({k: np.array([v]) for k, v in self.box.nominal_dict().items()})
        except QFTInputError as exc:      # the TransferFunction's own check: name the config keys
            key = {"delay": "delay", "transfer function denominator": "den"}.get(exc.field)
            raise QFTInputError(f"{field_name}.{key}" if key else field_name, exc.value,
                                f"{exc.allowed} (at the nominal parameters)") from None
        require_proper(num, den, f"{field_name} (at the nominal parameters)")
        if np.all(den[..., 0] == 0):
            raise QFTInputError(f"{field_name}.den[0]", 0.0, "the leading denominator coefficient is zero "
                                "at the nominal parameters; drop it")
        if np.any(delay < 0):
            raise QFTInputError(f"{field_name}.delay", delay.tolist(), "delay must be >= 0 s")
        # corners of the box too: a coefficient expression may go non-finite there
        try:
            d = len(self.box.uncertain)
            c_num, c_den, c_delay = self._coefficients(self.box.sample(method="vertices") if d <= 12 else
                                                       self.box.sample(4096, method="sobol", seed=0))
            finite: bool | np.bool_ = np.all(np.isfinite(c_num)) and np.all(np.isfinite(c_den))
            finite = finite and np.all(np.isfinite(c_delay)) and np.all(c_delay >= 0)
            finite = finite and not np.any(np.all(c_den == 0, axis=-1))
        except QFTInputError:
            finite = False
        if not finite:
            raise QFTInputError(field_name, self.description, "coefficients are not finite (or the delay is "
                                "negative, or the denominator zero) at some corner of the parameter box "
                                "(division by zero? a range through a singular value?)")

    def tf(self, params: dict) -> TransferFunction:
        """Batched transfer function for a sample dict (arrays of shape (n,))."""
        import jax.numpy as jnp
        p = {k: jnp.asarray(v, dtype=float) for k, v in params.items()}
        return self.fn(p)

    def nominal(self) -> TransferFunction:
        return self.tf({k: np.array([v]) for k, v in self.box.nominal_dict().items()})[0]

    def freqresp(self, params: dict, w_rad_s):
        """(n, len(w)) complex responses (a JAX array)."""
        import jax.numpy as jnp
        return self.tf(params).freqresp(jnp.asarray(w_rad_s, dtype=float))

    def radius_at(self, w_rad_s) -> np.ndarray:
        w = np.asarray(w_rad_s, float)
        if hasattr(self.radius, "freqresp"):       # a TransferFunction magnitude weight
            return np.abs(np.asarray(self.radius.freqresp(w)))
        return np.full(w.shape, float(self.radius))

