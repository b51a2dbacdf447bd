"""Expressions in scene files: a small whitelisted grammar compiled to torch.

A text such as `"(sqrt(x**2 + y**2) - R)**2 + z**2 - r**2"` is read with Python's `ast`
(mode "eval") and turned, once, into a tree of closures over torch operations. Python
never evaluates the text: anything outside the grammar is refused before anything runs.

Grammar (Python's syntax and precedence, so `-x**2` is `-(x**2)`):
    numbers     2, 0.5, 1e-3 (no strings, booleans or complex numbers)
    operators   binary + - * / **, unary - +, parentheses
    functions   sin cos tan exp log sqrt abs (one argument), min max (two or more)
    names       the variables the caller allows (coordinates, parameters) and `pi`
Everything else (attributes, subscripts, comparisons, `and`/`or`, conditionals, lambdas,
keyword arguments, calls of other names) raises `ExpressionError`, naming the token and
its column. Evaluation is differentiable and keeps the variables' dtype: Python numbers in
the text never turn float32 into float64. `sqrt` of a negative number is NaN, as in torch.
"""
import ast
import difflib
import math
import operator

import torch

from . import kernels

UNARY = {"sin": torch.sin, "cos": torch.cos, "tan": torch.tan, "exp": torch.exp,
         "log": torch.log, "sqrt": torch.sqrt, "abs": torch.abs}
FOLDED = {"min": torch.minimum, "max": torch.maximum}
FUNCTIONS = tuple(UNARY) + tuple(FOLDED)
CONSTANTS = {"pi": math.pi}
RESERVED = FUNCTIONS + tuple(CONSTANTS)  # names no variable may take

_BINARY = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
           ast.Div: operator.truediv, ast.Pow: torch.pow}
_SYMBOLS = {ast.FloorDiv: "//", ast.Mod: "%", ast.MatMult: "@", ast.LShift: "<<", ast.RShift: ">>",
            ast.BitOr: "|", ast.BitXor: "^", ast.BitAnd: "&", ast.Invert: "~", ast.Not: "not",
            ast.And: "and", ast.Or: "or", ast.Eq: "==", ast.NotEq: "!=", ast.Lt: "<", ast.LtE: "<=",
            ast.Gt: ">", ast.GtE: ">=", ast.Is: "is", ast.IsNot: "is not", ast.In: "in", ast.NotIn: "not in"}
_WORDS = {ast.Lambda: "lambda", ast.IfExp: "conditional expression", ast.Tuple: "tuple", ast.List: "list",
          ast.Dict: "dict", ast.Set: "set", ast.ListComp: "comprehension", ast.SetComp: "comprehension",
          ast.DictComp: "comprehension", ast.GeneratorExp: "generator", ast.JoinedStr: "f-string",
          ast.NamedExpr: "assignment ':='", ast.Starred: "starred expression", ast.Slice: "slice",
          ast.Await: "await", ast.Yield: "yield", ast.YieldFrom: "yield"}


class ExpressionError(ValueError):
    """A text outside the grammar, or a call without a variable's value. `key` names the
    scene-file key (or argument), `reason` says what is wrong, `column` where (1-based)."""

    def __init__(self, key, reason, column=None):
        self.key, self.reason, self.column = key, reason, column
        super().__init__(f"{key}: {reason}")


def _fold(function, *numbers):
    """A function of constants, computed once in float64 with torch's semantics (1/0 is inf)."""
    return function(*(torch.tensor(float(n), dtype=torch.float64) for n in numbers)).item()


class _Compiler:
    def __init__(self, text, names, key, lead=0):
        self.text, self.names, self.key, self.used, self.lead = text, tuple(names), key, set(), lead

    def where(self, node, column=None):
        """1-based character column (and line where the text has several) of a node."""
        line = self.text.splitlines()[node.lineno - 1] if self.text.splitlines() else ""
        offset = node.col_offset if column is None else column
        column = len(line.encode("utf-8")[:offset].decode("utf-8", "ignore")) + 1 + (self.lead if node.lineno == 1 else 0)
        return (f"line {node.lineno}, column {column}" if "\n" in self.text.strip() else f"column {column}"), column

    def token(self, node):
        text = ast.get_source_segment(self.text, node) or type(node).__name__
        return text if len(text) <= 40 else text[:37] + "..."

    def error(self, node, what, expected="", column=None, tail=""):
        where, col = self.where(node, column)
        return ExpressionError(self.key, f"{what} at {where}{tail}" + (f"; {expected}" if expected else ""), col)

    def after(self, left, right):
        """Byte offset of the operator between two nodes on one line (past spaces and ')')."""
        if left.end_lineno != right.lineno:
            return None
        line = self.text.splitlines()[left.end_lineno - 1].encode("utf-8")
        offset = left.end_col_offset
        while offset < right.col_offset and line[offset:offset + 1] in (b" ", b"\t", b")"):
            offset += 1
        return offset

    def expected(self):
        names = ", ".join(self.names + tuple(CONSTANTS))
        return f"expected one of {names}, or a function {', '.join(FUNCTIONS)}"

    def build(self, node):
        """(closure values -> tensor, constant or None) for one node."""
        if isinstance(node, ast.Constant):
            value = node.value
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                kind = "boolean" if isinstance(value, bool) else type(value).__name__.replace("str", "string")
                raise self.error(node, f"{kind} {self.token(node)} is not allowed", "expected a number, a name or a function call")
            try:
                value = float(value)
            except OverflowError:
                raise self.error(node, f"number {self.token(node)} is too large") from None
            return None, value
        if isinstance(node, ast.Name):
            if node.id in self.names:
                self.used.add(node.id)
                return (lambda values, name=node.id: values[name]), None
            if node.id in CONSTANTS:
                return None, CONSTANTS[node.id]
            if node.id in FUNCTIONS:
                raise self.error(node, f"function '{node.id}' without arguments", f"write {node.id}(...)")
            close = difflib.get_close_matches(node.id, self.names + RESERVED, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise self.error(node, f"unknown name '{node.id}'{hint}", self.expected())
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            inner, constant = self.build(node.operand)
            sign = isinstance(node.op, ast.USub)
            if constant is not None:
                return None, -constant if sign else constant
            return ((lambda values: -inner(values)) if sign else inner), None
        if isinstance(node, ast.BinOp):
            function = _BINARY.get(type(node.op))
            if function is None:
                symbol = _SYMBOLS[type(node.op)]
                hint = " (a power is **)" if symbol == "^" else ""
                raise self.error(node, f"operator '{symbol}' is not allowed", f"expected + - * / **{hint}",
                                 self.after(node.left, node.right))
            (left, a), (right, b) = self.build(node.left), self.build(node.right)
            if left is None and right is None:
                return None, _fold(function, a, b)
            if left is None:
                return (lambda values: function(a, right(values))), None
            if right is None:
                return (lambda values: function(left(values), b)), None
            return (lambda values: function(left(values), right(values))), None
        if isinstance(node, ast.Call):
            return self.call(node)
        if isinstance(node, ast.Attribute):
            column = node.end_col_offset - len(node.attr.encode("utf-8"))
            raise self.error(node, f"attribute access '.{node.attr}' is not allowed", column=max(column - 1, node.col_offset))
        if isinstance(node, ast.Subscript):
            column = self.after(node.value, node.slice)
            raise self.error(node, f"subscript '{self.token(node)}' is not allowed", column=column)
        if isinstance(node, ast.Compare):
            column = self.after(node.left, node.comparators[0])
            raise self.error(node, f"comparison '{_SYMBOLS[type(node.ops[0])]}' is not allowed", "expected + - * / **", column)
        if isinstance(node, (ast.BoolOp, ast.UnaryOp)):
            column = self.after(node.values[0], node.values[1]) if isinstance(node, ast.BoolOp) else None
            raise self.error(node, f"operator '{_SYMBOLS[type(node.op)]}' is not allowed", "expected + - * / **", column)
        word = _WORDS.get(type(node), type(node).__name__)
        raise self.error(node, f"{word} '{self.token(node)}' is not allowed")

    def call(self, node):
        if not isinstance(node.func, ast.Name):
            if isinstance(node.func, ast.Attribute):
                return self.build(node.func)
            raise self.error(node, f"calling '{self.token(node.func)}' is not allowed", f"expected a function {', '.join(FUNCTIONS)}")
        name = node.func.id
        if name not in FUNCTIONS:
            if name in self.names or name in CONSTANTS:
                raise self.error(node, f"'{name}' is not a function", f"expected a function {', '.join(FUNCTIONS)}")
            close = difflib.get_close_matches(name, FUNCTIONS, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise self.error(node, f"unknown function '{name}'{hint}", f"expected one of {', '.join(FUNCTIONS)}")
        for keyword in node.keywords:
            text = f"{keyword.arg}=" if keyword.arg else "**"
            raise self.error(keyword, f"keyword argument '{text}' of {name}() is not allowed")
        for argument in node.args:
            if isinstance(argument, ast.Starred):
                raise self.error(argument, f"starred argument '{self.token(argument)}' of {name}() is not allowed")
        count = len(node.args)
        if name in UNARY and count != 1:
            raise self.error(node, f"function '{name}'", tail=f" takes 1 argument, got {count}")
        if name in FOLDED and count < 2:
            raise self.error(node, f"function '{name}'", tail=f" takes 2 or more arguments, got {count}")
        arguments = [self.build(a) for a in node.args]
        function = UNARY.get(name) or FOLDED[name]
        if all(f is None for f, _ in arguments):
            result = _fold(function, arguments[0][1])
            for _, c in arguments[1:]:
                result = _fold(function, result, c)
            return None, result
        if name in UNARY:
            inner = arguments[0][0]
            return (lambda values: function(inner(values))), None

        def folded(values):
            tensors = [f(values) if f is not None else values.constant(c) for f, c in arguments]
            result = tensors[0]
            for tensor in tensors[1:]:
                result = function(result, tensor)
            return result
        return folded, None


class _Values(dict):
    """The variables of one evaluation, with constants made in their dtype and device."""

    def __init__(self, values, dtype, device):
        super().__init__(values)
        self.dtype, self.device = dtype, device

    def constant(self, value):
        return torch.tensor(value, dtype=self.dtype, device=self.device)


class Expression:
    """A compiled expression: `expression(**values) -> tensor`. `text` is the source,
    `names` the variables it uses (sorted), `allowed` those it may use. Values are tensors
    or numbers, broadcast as torch does; the result has the broadcast shape of all the
    values passed (a constant too), their dtype (the largest tensor's) and device."""

    def __init__(self, text, allowed, key, function, constant, names):
        self.text, self.allowed, self.key, self.names = text, tuple(allowed), key, tuple(sorted(names))
        self._function, self._constant = function, constant

    def __call__(self, **values):
        missing = [name for name in self.names if name not in values]
        if missing:
            raise ExpressionError(self.key, f"no value given for {', '.join(missing)} (the expression {self.text!r} uses them)")
        tensors = [v for v in values.values() if isinstance(v, torch.Tensor)]
        largest = max(tensors, key=lambda t: t.dim()) if tensors else None
        dtype = largest.dtype if largest is not None and largest.is_floating_point() else torch.get_default_dtype()
        device = largest.device if largest is not None else torch.device("cpu")
        values = _Values({k: v if isinstance(v, torch.Tensor) else torch.as_tensor(v, dtype=dtype, device=device)
                          for k, v in values.items()}, dtype, device)
        shape = kernels.broadcast_shape(*(v.shape for v in values.values()))
        result = values.constant(self._constant) if self._function is None else self._function(values)
        if result.shape != shape:
            result = torch.zeros(shape, dtype=result.dtype, device=result.device) + result
        return result

    def __reduce__(self):  # pickles as its text (closures do not pickle)
        return compile_expression, (self.text, self.allowed, self.key)

    def __repr__(self):
        return f"Expression({self.text!r})"


def compile_expression(text, names, key="expression"):
    """An `Expression` from `text`, which may use the variables `names` (a sequence of
    identifiers, none of them a function name or `pi`). Errors name `key`."""
    names = tuple(names)
    clash = [n for n in names if n in RESERVED]
    if clash:
        raise ExpressionError(key, f"the variable name '{clash[0]}' is taken by a function or constant "
                                   f"({', '.join(RESERVED)})")
    if not isinstance(text, str) or not text.strip():
        raise ExpressionError(key, f"expected a non-empty expression text, got {text!r}")
    source, lead = text.strip(), len(text) - len(text.lstrip())
    try:
        tree = ast.parse(source, mode="eval")
    except SyntaxError as error:
        column = (error.offset or 1) + (lead if (error.lineno or 1) == 1 else 0)
        raise ExpressionError(key, f"not a valid expression: {error.msg} at column {column}", column) from None
    except (ValueError, RecursionError, MemoryError) as error:
        raise ExpressionError(key, f"not a valid expression: {error}") from None
    compiler = _Compiler(source, names, key, lead)
    try:
        function, constant = compiler.build(tree.body)
    except RecursionError:
        raise ExpressionError(key, "the expression is nested too deeply") from None
    return Expression(text, names, key, function, constant, compiler.used)
