"""Argument checks and tensor conversion shared by the core.

Every public function converts its inputs here, so that a bad input fails with a
message naming the argument, the expected shape and what came in.
"""
import re

import torch


def as_tensor(value, name, like=None, dtype=None):
    """Return `value` as a floating tensor.

    Tensors keep their device and dtype (an integer tensor becomes the default float
    dtype); lists and numbers take the device and dtype of `like` when given, else the
    torch defaults.
    """
    if isinstance(value, torch.Tensor):
        if not value.is_floating_point():
            value = value.to(dtype or (like.dtype if like is not None else torch.get_default_dtype()))
        return value
    try:
        if like is not None:
            return torch.as_tensor(value, dtype=dtype or like.dtype, device=like.device)
        return torch.as_tensor(value, dtype=dtype or torch.get_default_dtype())
    except (TypeError, ValueError, RuntimeError) as error:
        raise TypeError(f"{name}: expected a tensor or a nested list of numbers, got a {type(value).__name__} ({error})") from None


# Splits "[3] or [m, 3]" and "a number, [m] or [m, 1]" at the commas and "or"s outside brackets.
_ALTERNATIVES = re.compile(r"(?:, | or )(?![^\[]*\])")
_SHAPE_WITH_WORDS = re.compile(r"(\[[^\]]*\])(?: (.+))?$")


def expected_shapes(expected):
    """The phrase for the shapes an argument may have: ("a number", "[4]", "[4, 1]") ->
    "a number, a [4] or a [4, 1] tensor".

    `expected`: the alternatives, a sequence of strings or one string that separates them
    with ", " and " or " ("[3] or [m, 3]"). A shape is written in brackets and may carry
    a word after it ("[F, 3] integers" -> "a [F, 3] tensor of integers"); anything else
    ("a number") is kept as it is."""
    parts = _ALTERNATIVES.split(expected) if isinstance(expected, str) else list(expected)
    words = []
    for i, part in enumerate(parts):
        shape = _SHAPE_WITH_WORDS.match(part.strip())
        if shape is None:
            words.append(part.strip())
        elif i == len(parts) - 1:
            words.append(f"a {shape.group(1)} tensor" + (f" of {shape.group(2)}" if shape.group(2) else ""))
        else:
            words.append(f"a {shape.group(1)}" + (f" tensor of {shape.group(2)}" if shape.group(2) else ""))
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " or " + words[-1]


def shape_of(value):
    """What came in, for a message: "shape [5, 2]" for a tensor, else "a str" (its type)."""
    if isinstance(value, torch.Tensor):
        return f"shape [{', '.join(str(n) for n in value.shape)}]"
    return f"a {type(value).__name__}"


def shape_error(name, expected, value, note=None):
    """The ValueError for an argument of the wrong shape, in the one form every shape
    error of the core has: "NAME: expected a [3] or a [m, 3] tensor, got shape [5, 2]"
    (`expected` as `expected_shapes` takes it; `note`, a hint added in parentheses)."""
    hint = f" ({note})" if note else ""
    return ValueError(f"{name}: expected {expected_shapes(expected)}{hint}, got {shape_of(value)}")


def points(value, name, like=None):
    """Points as `[m, 3]` from `[3]`, `[1, 3]` or `[m, 3]`."""
    value = as_tensor(value, name, like)
    if value.ndim == 1 and value.shape[0] == 3:
        return value.unsqueeze(0)
    if value.ndim == 2 and value.shape[1] == 3:
        return value
    raise shape_error(name, ("[3]", "[m, 3]"), value)


def rays(value, name="ray"):
    """A ray batch as `[m, 2, 3]` from `[2, 3]` or `[m, 2, 3]`."""
    value = as_tensor(value, name)
    if value.ndim == 2 and tuple(value.shape) == (2, 3):
        return value.unsqueeze(0)
    if value.ndim == 3 and tuple(value.shape[1:]) == (2, 3):
        return value
    raise shape_error(name, ("[2, 3]", "[m, 2, 3]"), value)


def per_ray(value, name, m, like):
    """A per-ray scalar as `[m]` from a number, `[1]`, `[m]` or `[m, 1]`."""
    value = as_tensor(value, name, like)
    if value.ndim == 2 and value.shape[1] == 1:
        value = value[:, 0]
    if value.ndim == 0:
        value = value.reshape(1)
    if value.ndim != 1 or value.shape[0] not in (1, m):
        raise shape_error(name, ("a number", f"[{m}]", f"[{m}, 1]"), value)
    return value.expand(m) if value.shape[0] == 1 else value


def broadcast_rows(name_a, a, name_b, b):
    """Broadcast two row batches `[ma, ...]`, `[mb, ...]` where one of ma, mb is 1 or both agree."""
    ma, mb = a.shape[0], b.shape[0]
    if ma != mb and 1 not in (ma, mb):
        raise ValueError(f"{name_a}, {name_b}: expected as many rows in each, or one row in either, got {ma} and {mb} rows")
    m = max(ma, mb)
    return a.expand(m, *a.shape[1:]), b.expand(m, *b.shape[1:])


def triangles(value, name="triangles"):
    """A triangle soup as `[T, 3, 3]` from `[3, 3]` or `[T, 3, 3]`."""
    value = as_tensor(value, name)
    if value.ndim == 2 and tuple(value.shape) == (3, 3):
        value = value.unsqueeze(0)
    if value.ndim != 3 or tuple(value.shape[1:]) != (3, 3):
        raise shape_error(name, ("[3, 3]", "[T, 3, 3]"), value)
    return value


def geometry(value, name, like=None):
    """A floating tensor for geometry given by the user: tensors keep their dtype and
    device; Python numbers and lists become float64 (or `like`'s dtype), so that a
    float64 trace of a scene written as numbers loses no digits. `Surface.to` casts."""
    if isinstance(value, torch.Tensor):
        return as_tensor(value, name)
    return as_tensor(value, name, like, dtype=torch.float64 if like is None else like.dtype)
