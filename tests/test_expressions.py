"""The scene files' expression grammar: values, dtypes, gradients, and everything it refuses."""
import ast
import builtins
import math
import pickle

import numpy as np
import pytest
import torch

from core.expressions import ExpressionError, compile_expression

XYZ = ("x", "y", "z", "R", "r")
GRID = np.linspace(-1.7, 2.3, 9)


def evaluate(text, names=("x", "y", "z"), **values):
    tensors = {k: torch.tensor(v, dtype=torch.float64) for k, v in values.items()}
    return compile_expression(text, names)(**tensors).numpy()


@pytest.mark.parametrize("text, reference", [
    ("(sqrt(x**2 + y**2) - 2.0)**2 + z**2 - 0.25",
     lambda x, y, z: (np.hypot(x, y) - 2.0) ** 2 + z ** 2 - 0.25),
    ("sin(x) * cos(y) + sin(y) * cos(z) + sin(z) * cos(x)",
     lambda x, y, z: np.sin(x) * np.cos(y) + np.sin(y) * np.cos(z) + np.sin(z) * np.cos(x)),
    ("min(x, y, z) - max(x, 0.5, -y)", lambda x, y, z: np.minimum(np.minimum(x, y), z) - np.maximum(np.maximum(x, 0.5), -y)),
    ("-x**2", lambda x, y, z: -(x ** 2)),
    ("-x**2 + +y - -z", lambda x, y, z: -(x ** 2) + y + z),
    ("2 ** x + 0.5 ** (y / 3)", lambda x, y, z: 2.0 ** x + 0.5 ** (y / 3)),
    ("x ** 3 / (1 + exp(abs(y))) - log(1 + z**2) * tan(x / 4)",
     lambda x, y, z: x ** 3 / (1 + np.exp(np.abs(y))) - np.log(1 + z ** 2) * np.tan(x / 4)),
    ("2 * pi * x - 3 * 4 ** 0.5", lambda x, y, z: 2 * math.pi * x - 3 * 2.0),
    ("x - y - z", lambda x, y, z: (x - y) - z),  # left-associative
    ("2 ** 3 ** 0.5 * x", lambda x, y, z: 2 ** (3 ** 0.5) * x),  # ** is right-associative
])
def test_values_match_numpy_in_float64(text, reference):
    x, y, z = np.meshgrid(GRID, GRID[::-1] * 0.7, GRID * 0.4 + 0.1, indexing="ij")
    x, y, z = x.ravel(), y.ravel(), z.ravel()
    got = evaluate(text, x=x, y=y, z=z)
    assert got.dtype == np.float64 and got.shape == x.shape
    np.testing.assert_allclose(got, reference(x, y, z), rtol=1e-13, atol=1e-13)


def test_sqrt_of_a_negative_is_nan_and_names_are_sorted():
    e = compile_expression("sqrt(z) + y", ("z", "y", "x"))
    assert e.names == ("y", "z")
    out = e(z=torch.tensor([-1.0, 4.0], dtype=torch.float64), y=0.0)
    assert math.isnan(out[0]) and out[1] == 2.0


def test_float32_stays_float32_and_constants_broadcast():
    x = torch.linspace(0, 1, 7, dtype=torch.float32)
    for text in ("x * 0.1 + 3.5", "2.0 ** x", "min(x, 0.3, 1e-3)", "sin(0.5) + x", "x ** 2.5 - pi"):
        out = compile_expression(text, "xy")(x=x, y=2.0)
        assert out.dtype == torch.float32 and out.shape == (7,), text
    constant = compile_expression("2.0 * 3 - 1", "xy")
    out = constant(x=x, y=x)
    assert out.dtype == torch.float32 and out.shape == (7,) and torch.all(out == 5.0)
    assert compile_expression("a", ("a", "x"))(a=0.5, x=x).shape == (7,)  # a parameter alone
    assert compile_expression("x", "x")(x=x.double()).dtype == torch.float64


def test_gradient_of_a_parameter_matches_the_derivative():
    x = torch.linspace(-1, 1, 11, dtype=torch.float64)
    a = torch.tensor(0.7, dtype=torch.float64, requires_grad=True)
    b = torch.tensor(1.3, dtype=torch.float64, requires_grad=True)
    f = compile_expression("a * sin(x) ** 2 + b ** x + min(a, 2, b)", ("x", "a", "b"))(x=x, a=a, b=b)
    f.sum().backward()
    np.testing.assert_allclose(a.grad.item(), float((torch.sin(x) ** 2).sum()) + 11.0, rtol=1e-12)
    np.testing.assert_allclose(b.grad.item(), float((x * 1.3 ** (x - 1)).sum()), rtol=1e-12)
    # a float base with a tensor exponent: d/dc 2**c = 2**c ln 2
    c = torch.tensor([0.5, 1.5], dtype=torch.float64, requires_grad=True)
    compile_expression("2 ** c", "c")(c=c).sum().backward()
    np.testing.assert_allclose(c.grad.numpy(), 2.0 ** np.array([0.5, 1.5]) * math.log(2), rtol=1e-12)


def test_it_pickles_as_its_text():
    e = compile_expression("R * x + r", XYZ, key="element[3].expression")
    back = pickle.loads(pickle.dumps(e))
    assert back.text == e.text and back.key == e.key and back.names == ("R", "r", "x")
    assert float(back(x=torch.tensor([2.0]), R=3.0, r=1.0)[0]) == 7.0


@pytest.mark.parametrize("text, fragments", [
    ("__import__('os')", ["unknown function '__import__'", "column 1"]),
    ("x.real", ["attribute access '.real'", "column 2"]),
    ("x[0]", ["subscript 'x[0]'", "column 2"]),
    ("foo(x)", ["unknown function 'foo'", "column 1", "sin, cos"]),
    ("lambda: 1", ["lambda", "column 1"]),
    ("x if y else z", ["conditional expression 'x if y else z'", "column 1"]),
    ("x < y", ["comparison '<'", "column 3"]),
    ("'a'", ["string 'a'", "column 1"]),
    ("sin(x, y)", ["function 'sin' at column 1 takes 1 argument, got 2"]),
    ("min(x)", ["function 'min' at column 1 takes 2 or more arguments, got 1"]),
    ("open('f')", ["unknown function 'open'", "column 1"]),
    ("x + 2 * foo", ["unknown name 'foo' at column 9", "expected one of x, y, z, R, r, pi, or a function sin"]),
    ("(x).__class__", ["attribute access '.__class__'", "column 4"]),
    ("x(1)", ["'x' is not a function", "column 1"]),
    ("x ^ 2", ["operator '^'", "column 3", "**"]),
    ("x and y", ["operator 'and'", "column 3"]),
    ("True + x", ["boolean True", "column 1"]),
    ("2j * x", ["complex 2j", "column 1"]),
    ("sin(x=1)", ["keyword argument 'x='", "column 5"]),
    ("max(*x)", ["starred argument '*x'", "column 5"]),
    ("sin + 1", ["function 'sin' without arguments", "column 1"]),
    ("os.system('ls')", ["attribute access '.system'"]),
    ("x +", ["not a valid expression"]),
    ("", ["expected a non-empty expression"]),
])
def test_refused_with_the_token_and_its_column(text, fragments):
    with pytest.raises(ExpressionError) as caught:
        compile_expression(text, XYZ, key="element[0].expression")
    message = str(caught.value)
    assert message.startswith("element[0].expression: ") and caught.value.key == "element[0].expression"
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    assert isinstance(caught.value, ValueError)


def test_names_that_clash_with_functions_and_missing_values():
    with pytest.raises(ExpressionError, match="variable name 'sin'"):
        compile_expression("x", ("x", "sin"))
    with pytest.raises(ExpressionError, match="no value given for r"):
        compile_expression("x + r", XYZ)(x=1.0)


def test_compiling_runs_nothing(monkeypatch):
    """Only `ast` parsing happens: no eval, no exec, no compile to code, no import."""
    calls = []
    real_compile, real_import = builtins.compile, builtins.__import__

    def watched_compile(source, filename, mode, flags=0, *args, **kwargs):
        calls.append(("compile", flags & ast.PyCF_ONLY_AST))
        return real_compile(source, filename, mode, flags, *args, **kwargs)

    def watched_import(name, *args, **kwargs):
        calls.append(("import", name))
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "compile", watched_compile)
    monkeypatch.setattr(builtins, "__import__", watched_import)
    monkeypatch.setattr(builtins, "eval", lambda *a, **k: pytest.fail("eval was called"))
    monkeypatch.setattr(builtins, "exec", lambda *a, **k: pytest.fail("exec was called"))
    calls.clear()  # monkeypatch itself imports
    refused = []
    for text in ("__import__('os').system('echo pwned')", "print('side effect')", "exec('1')"):
        try:
            compile_expression(text, XYZ)
        except ExpressionError as error:
            refused.append(error)
    expression = compile_expression("sqrt(x**2 + y**2) - R", XYZ)
    monkeypatch.undo()
    assert len(refused) == 3
    assert calls and all(kind == "compile" and only_ast for kind, only_ast in calls), calls
    assert float(expression(x=torch.tensor([3.0]), y=4.0, R=1.0)[0]) == 4.0
