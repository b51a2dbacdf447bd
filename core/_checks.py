"""Argument checks and tensor conversion shared by the core.

Every public function converts its inputs here, so that a bad input fails with a
message naming the argument, the expected shape and what came in.
"""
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
        raise TypeError(f"{name}: expected a tensor or a nested list of numbers, got {type(value).__name__} ({error})") from None


def shape_error(name, expected, value):
    got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
    return ValueError(f"{name}: expected shape {expected}, got {got}")


def points(value, name, like=None):
    """Points as `[m, 3]` from `[3]`, `[1, 3]` or `[m, 3]`."""
    value = as_tensor(value, name, like)
    if value.ndim == 1 and value.shape[0] == 3:
        return value.unsqueeze(0)
    if value.ndim == 2 and value.shape[1] == 3:
        return value
    raise shape_error(name, "[3] or [m, 3]", value)


def rays(value, name="ray"):
    """A ray batch as `[m, 2, 3]` from `[2, 3]` or `[m, 2, 3]`."""
    value = as_tensor(value, name)
    if value.ndim == 2 and tuple(value.shape) == (2, 3):
        return value.unsqueeze(0)
    if value.ndim == 3 and tuple(value.shape[1:]) == (2, 3):
        return value
    raise shape_error(name, "[2, 3] or [m, 2, 3]", value)


def per_ray(value, name, m, like):
    """A per-ray scalar as `[m]` from a number, `[1]`, `[m]` or `[m, 1]`."""
    value = as_tensor(value, name, like)
    if value.ndim == 2 and value.shape[1] == 1:
        value = value[:, 0]
    if value.ndim == 0:
        value = value.reshape(1)
    if value.ndim != 1 or value.shape[0] not in (1, m):
        raise shape_error(name, f"a number, [{m}] or [{m}, 1]", value)
    return value.expand(m) if value.shape[0] == 1 else value


def broadcast_rows(name_a, a, name_b, b):
    """Broadcast two row batches `[ma, ...]`, `[mb, ...]` where one of ma, mb is 1 or both agree."""
    ma, mb = a.shape[0], b.shape[0]
    if ma != mb and 1 not in (ma, mb):
        raise ValueError(f"{name_a} has {ma} rows and {name_b} has {mb}: expected equal counts, or one of them 1")
    m = max(ma, mb)
    return a.expand(m, *a.shape[1:]), b.expand(m, *b.shape[1:])


def triangles(value, name="triangles"):
    """A triangle soup as `[T, 3, 3]` from `[3, 3]` or `[T, 3, 3]`."""
    value = as_tensor(value, name)
    if value.ndim == 2 and tuple(value.shape) == (3, 3):
        value = value.unsqueeze(0)
    if value.ndim != 3 or tuple(value.shape[1:]) != (3, 3):
        raise shape_error(name, "[3, 3] or [T, 3, 3]", value)
    return value


def geometry(value, name, like=None):
    """A floating tensor for geometry given by the user: tensors keep their dtype and
    device; Python numbers and lists become float64 (or `like`'s dtype), so that a
    float64 trace of a scene written as numbers loses no digits. `Surface.to` casts."""
    if isinstance(value, torch.Tensor):
        return as_tensor(value, name)
    return as_tensor(value, name, like, dtype=torch.float64 if like is None else like.dtype)
