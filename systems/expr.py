"""A restricted expression language for system files.

System and effect files write equations as strings such as ``"kT*w**2 + g"``. They are
parsed with :mod:`ast`, checked against a whitelist (arithmetic, comparisons, a fixed set
of math functions, ``a if c else b``) and translated to Python source that Numba compiles.
Nothing in a system file is ever passed to ``eval`` unchecked.
"""

from __future__ import annotations

import ast
import functools
import math
from collections.abc import Callable, Mapping

import numpy as np

from .errors import SystemFileError

#: Functions an expression may call, with the source each one translates to.
FUNCTIONS: dict[str, str] = {
    "sin": "math.sin",
    "cos": "math.cos",
    "tan": "math.tan",
    "asin": "math.asin",
    "acos": "math.acos",
    "atan": "math.atan",
    "atan2": "math.atan2",
    "sinh": "math.sinh",
    "cosh": "math.cosh",
    "tanh": "math.tanh",
    "exp": "math.exp",
    "log": "math.log",
    "sqrt": "math.sqrt",
    "abs": "abs",
    "sign": "_sign",
    "min": "min",
    "max": "max",
    "clip": "_clip",
}


#: The same functions over numpy arrays, element by element (:func:`vectorised`).
NUMPY_FUNCTIONS: dict[str, str] = {
    **{k: f"np.{k}" for k in ("sin", "cos", "tan", "sinh", "cosh", "tanh", "exp", "log")},
    **{k: f"np.{k}" for k in ("sqrt", "abs", "sign", "clip")},
    "asin": "np.arcsin",
    "acos": "np.arccos",
    "atan": "np.arctan",
    "atan2": "np.arctan2",
    "min": "_vmin",
    "max": "_vmax",
}


def _sign(v: float) -> float:
    return float((v > 0) - (v < 0))


def _clip(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)


_ARITY = {"atan2": 2, "clip": 3}
_BINOPS = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}
_CMPOPS = {ast.Lt: "<", ast.LtE: "<=", ast.Gt: ">", ast.GtE: ">=", ast.Eq: "==", ast.NotEq: "!="}

#: The one special form: ``delayed(u, tau)`` is the control ``u`` at time ``t - tau``.
DELAY_FUNCTION = "delayed"


def parse(text: str, where: str) -> ast.expr:
    """Parse one expression; ``where`` names it in error messages (file and key)."""
    if not isinstance(text, str | int | float):
        raise SystemFileError(f"{where}: expected an expression string, got {text!r}")
    try:
        tree = ast.parse(str(text).strip(), mode="eval")
    except SyntaxError as exc:
        raise SystemFileError(f"{where}: cannot parse {text!r}: {exc.msg}") from None
    return tree.body


def names_in(node: ast.expr) -> set[str]:
    """The variable names an expression reads (function names excluded)."""
    funcs = {id(s.func) for s in ast.walk(node) if isinstance(s, ast.Call)}
    return {s.id for s in ast.walk(node) if isinstance(s, ast.Name) and id(s) not in funcs}


def delay_params(node: ast.expr) -> list[str]:
    """The parameter names used as delays in ``delayed(u, tau)`` forms."""
    return [
        n.args[1].id
        for n in ast.walk(node)
        if isinstance(n, ast.Call)
        and isinstance(n.func, ast.Name)
        and n.func.id == DELAY_FUNCTION
        and len(n.args) == 2
        and isinstance(n.args[1], ast.Name)
    ]


def translate(
    node: ast.expr,
    symbols: Mapping[str, str],
    where: str,
    delayed: Callable[[str, str], str] | None = None,
    numpy: bool = False,
) -> str:
    """Translate a parsed expression into Python/Numba source.

    ``symbols`` maps each allowed name to the source it becomes (a local variable or a
    numeric literal). ``delayed(control, param)`` gives the source for the special form
    ``delayed(u, tau)``; where it is ``None`` the form is not allowed. ``numpy``: the
    source computes element by element over arrays (:data:`NUMPY_FUNCTIONS`,
    ``np.where`` for ``a if c else b``).
    """
    functions = NUMPY_FUNCTIONS if numpy else FUNCTIONS

    def go(n: ast.expr) -> str:
        if isinstance(n, ast.Constant):
            if isinstance(n.value, bool) or not isinstance(n.value, int | float):
                raise SystemFileError(f"{where}: only numbers are allowed, not {n.value!r}")
            if not math.isfinite(float(n.value)):
                raise SystemFileError(f"{where}: {n.value!r} is not a finite number")
            return repr(float(n.value))
        if isinstance(n, ast.Name):
            if n.id not in symbols:
                known = ", ".join(sorted(symbols)) or "none"
                raise SystemFileError(f"{where}: unknown name {n.id!r} (known: {known})")
            return symbols[n.id]
        if isinstance(n, ast.BinOp) and type(n.op) in _BINOPS:
            return f"({go(n.left)} {_BINOPS[type(n.op)]} {go(n.right)})"
        if isinstance(n, ast.UnaryOp) and isinstance(n.op, ast.USub | ast.UAdd):
            return f"({'-' if isinstance(n.op, ast.USub) else '+'}{go(n.operand)})"
        if isinstance(n, ast.Compare) and len(n.ops) == 1 and type(n.ops[0]) in _CMPOPS:
            return f"({go(n.left)} {_CMPOPS[type(n.ops[0])]} {go(n.comparators[0])})"
        if isinstance(n, ast.IfExp):
            if numpy:
                return f"np.where({go(n.test)}, {go(n.body)}, {go(n.orelse)})"
            return f"({go(n.body)} if {go(n.test)} else {go(n.orelse)})"
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and not n.keywords:
            name = n.func.id
            if name == DELAY_FUNCTION:
                if delayed is None:
                    raise SystemFileError(f"{where}: delayed(...) is only allowed in effects")
                if len(n.args) != 2 or not all(isinstance(a, ast.Name) for a in n.args):
                    raise SystemFileError(f"{where}: write delayed(<control>, <parameter>)")
                return delayed(n.args[0].id, n.args[1].id)  # type: ignore[attr-defined]
            if name not in FUNCTIONS:
                allowed = ", ".join(sorted(FUNCTIONS))
                raise SystemFileError(
                    f"{where}: function {name!r} not allowed (allowed: {allowed})"
                )
            arity = _ARITY.get(name)
            if arity is not None and len(n.args) != arity:
                raise SystemFileError(f"{where}: {name} takes {arity} arguments")
            if name in ("min", "max") and len(n.args) < 2:
                raise SystemFileError(f"{where}: {name} takes at least 2 arguments")
            if arity is None and name not in ("min", "max") and len(n.args) != 1:
                raise SystemFileError(f"{where}: {name} takes 1 argument")
            return f"{functions[name]}({', '.join(go(a) for a in n.args)})"
        raise SystemFileError(f"{where}: {ast.unparse(n)!r} is not an allowed expression")

    return go(node)


def evaluate(text: str | float, values: Mapping[str, float], where: str) -> float:
    """Evaluate an expression of already-known numbers (used for derived constants)."""
    node = parse(text, where) if isinstance(text, str) else ast.Constant(float(text))
    source = translate(node, {k: f"_v[{k!r}]" for k in values}, where)
    env = {"math": math, "_sign": _sign, "_clip": _clip}
    try:
        return float(eval(source, env, {"_v": dict(values)}))
    except (ArithmeticError, ValueError) as exc:
        raise SystemFileError(f"{where}: {text!r} cannot be evaluated: {exc}") from None


def _vmin(*args: object) -> object:
    return functools.reduce(np.minimum, args)


def _vmax(*args: object) -> object:
    return functools.reduce(np.maximum, args)


def vectorised(text: str | float, names: list[str], where: str) -> Callable[..., np.ndarray]:
    """An expression as a function of arrays: ``fn(values)`` with ``values`` mapping each
    of ``names`` to a number or an array (N,) gives the expression's value, broadcast.

    For the many evaluations of a fit (``reachaudit identify``), where the constants
    change between calls and compiling each set would take seconds.
    """
    node = parse(text, where) if isinstance(text, str) else ast.Constant(float(text))
    source = translate(node, {k: f"_v[{k!r}]" for k in names}, where, numpy=True)
    code = compile(source, where, "eval")
    env = {"np": np, "_vmin": _vmin, "_vmax": _vmax}

    def fn(values: Mapping[str, object]) -> np.ndarray:
        with np.errstate(all="ignore"):
            return np.asarray(eval(code, env, {"_v": values}), dtype=np.float64)

    return fn
