"""The restricted expression language of system files."""

from __future__ import annotations

import math

import pytest

from reachaudit.systems.errors import SystemFileError
from reachaudit.systems.expr import evaluate, parse, translate


def test_constants_evaluate_in_order_with_math() -> None:
    assert evaluate("1/0.15", {}, "k") == pytest.approx(6.6666667)
    assert evaluate("2*sqrt(a) + max(a, 1, 2)", {"a": 9.0}, "k") == pytest.approx(15.0)
    assert evaluate("sign(-3) + clip(5, 0, 2)", {}, "k") == 1.0
    assert evaluate("1 if a > 2 else -1", {"a": 3.0}, "k") == 1.0
    assert evaluate(3, {}, "k") == 3.0
    assert evaluate("atan2(1, 1)", {}, "k") == pytest.approx(math.pi / 4)


@pytest.mark.parametrize(
    "text",
    [
        "__import__('os').system('true')",
        "a.__class__",
        "(lambda: 1)()",
        "[1, 2]",
        "a[0]",
        "'text'",
        "open('f')",
        "sin(a, a)",
        "min(a)",
        "a < b < c",
        "f(x=1)",
        "True",
    ],
)
def test_anything_but_arithmetic_is_refused(text: str) -> None:
    with pytest.raises(SystemFileError, match="where"):
        translate(parse(text, "where"), {"a": "a", "b": "b", "c": "c"}, "where")


def test_delayed_form_only_where_allowed() -> None:
    node = parse("u - delayed(u, tau)", "e")
    with pytest.raises(SystemFileError, match="only allowed in effects"):
        translate(node, {"u": "c_u", "tau": "p_tau"}, "e")
    out = translate(node, {"u": "c_u", "tau": "p_tau"}, "e", lambda c, p: f"lag_{c}_{p}")
    assert out == "(c_u - lag_u_tau)"


def test_syntax_error_names_where() -> None:
    with pytest.raises(SystemFileError, match=r"file.toml: h\[0\]: cannot parse"):
        parse("1 +", "file.toml: h[0]")
