"""Conversions shared by the bridge: tensors to contiguous NumPy arrays, linking objects."""
import bpy
import numpy as np
import torch


def array(value, name, shape, dtype=np.float32, finite=True):
    """`value` (tensor, array or nested list) as a C-contiguous NumPy array of `dtype`.

    `shape` is a tuple whose entries are ints (fixed) or None (any); a mismatch raises a
    ValueError naming `name`, the expected shape and what came in. Non-finite values
    raise too (Blender would silently draw garbage).
    """
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        out = np.asarray(value, dtype=dtype, order="C")
    except (TypeError, ValueError) as error:
        raise TypeError(f"{name}: expected a tensor or an array of numbers, got {type(value).__name__} ({error})") from None
    if out.ndim != len(shape) or any(want is not None and want != got for want, got in zip(shape, out.shape)):
        expected = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name}: expected shape {expected}, got {tuple(out.shape)}")
    if finite and np.issubdtype(out.dtype, np.floating) and not np.isfinite(out).all():
        bad = int((~np.isfinite(out)).sum())
        raise ValueError(f"{name}: expected finite numbers, got {bad} NaN or infinite value(s)")
    return out


def per_item(value, name, count, dtype=np.float32):
    """A number or a `[count]` sequence as a `[count]` array."""
    out = array(value, name, (None,) if np.ndim(value) else (), dtype)
    if out.ndim == 0:
        return np.full(count, out, dtype=dtype)
    if out.shape[0] != count:
        raise ValueError(f"{name}: expected a number or shape [{count}], got {tuple(out.shape)}")
    return out


def rgba(color, name="color"):
    """An RGB or RGBA sequence as an RGBA tuple of floats (alpha 1 when not given)."""
    values = [float(v) for v in (color.tolist() if isinstance(color, torch.Tensor) else color)]
    if len(values) not in (3, 4):
        raise ValueError(f"{name}: expected 3 or 4 numbers (linear RGB[A]), got {values!r}")
    return tuple(values) + ((1.0,) if len(values) == 3 else ())


def scene_of(scene=None):
    return scene if scene is not None else bpy.context.scene


def link(obj, collection=None, scene=None):
    """Link `obj` into `collection` (default: the scene's master collection); returns obj."""
    (collection if collection is not None else scene_of(scene).collection).objects.link(obj)
    return obj


def new_object(name, data, collection=None, scene=None, kind=None):
    """A new object holding `data`, linked into the scene; `kind` is stored as `obj['odak_kind']`."""
    obj = bpy.data.objects.new(name, data)
    if kind is not None:
        obj["odak_kind"] = kind
    return link(obj, collection, scene)

