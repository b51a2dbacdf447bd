"""Counting host synchronisations without a GPU.

On CUDA a host synchronisation is any operation whose result the host must read before
it can go on: a tensor's value read as a Python number (`bool(t)`, `float(t)`,
`t.item()`, `t.tolist()`: ATen's `_local_scalar_dense`), and the operations whose output
shape depends on the data (`nonzero`, `masked_select`, indexing with a bool mask,
`unique`, `repeat_interleave` without `output_size`, `equal`, `bincount`), and a tensor
made from host data (`torch.tensor(...)`, ATen's `lift_fresh`: on CUDA a copy from
pageable memory that waits). `CountSyncs`
is a `TorchDispatchMode` that counts these calls on any device, so the property "this
loop never waits for the device" can be tested on a CPU:

    with CountSyncs() as syncs:
        ...
    syncs.count, syncs.names  # how many, and which

`counting(owner, name)` counts inside each call of one method or function (say
`core.tracer.Tracer.run_masked`, the bounce loop) while the rest of the program runs.
"""
import functools
from collections import Counter
from contextlib import contextmanager

import torch
from torch.utils._python_dispatch import TorchDispatchMode

_READS = {"_local_scalar_dense", "nonzero", "nonzero_numpy", "masked_select", "unique", "_unique", "_unique2",
          "unique_dim", "unique_consecutive", "equal", "is_nonzero", "bincount", "masked_scatter", "argwhere",
          "histc", "lift_fresh"}


def _is_sync(func, args, kwargs):
    name = func.overloadpacket.__name__
    if name in _READS:
        return True
    if name == "repeat_interleave":
        return kwargs.get("output_size") is None
    if name in ("index", "index_put", "index_put_", "_index_put_impl_"):
        indices = args[1] if len(args) > 1 else kwargs.get("indices", ())
        return any(isinstance(i, torch.Tensor) and i.dtype in (torch.bool, torch.uint8) for i in indices or ())
    return False


class CountSyncs(TorchDispatchMode):
    """Counts the host synchronisations (see the module) of the operations run inside it.
    `count`: how many; `names`: a Counter by op; `stacks`: with `keep_stacks=True`, the
    Python stack (file:line of this project's frames) of each, for finding them."""

    def __init__(self, keep_stacks=False):
        super().__init__()
        self.count, self.names, self.stacks, self.keep_stacks = 0, Counter(), [], keep_stacks
        self.paused = False

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if not self.paused and _is_sync(func, args, kwargs):
            self.count += 1
            self.names[func.overloadpacket.__name__] += 1
            if self.keep_stacks:
                import traceback

                frames = [f"{f.filename.split('/')[-2]}/{f.filename.split('/')[-1]}:{f.lineno} {f.name}"
                          for f in traceback.extract_stack()[:-1] if "/core/" in f.filename and "syncs.py" not in f.filename]
                self.stacks.append((func.overloadpacket.__name__, frames[-4:]))
        return func(*args, **kwargs)


@contextmanager
def counting(owner, name, keep_stacks=False):
    """`with counting(Tracer, "run_masked") as calls:` `owner.name` (a method or a module's
    function) is replaced for the duration by a wrapper that counts the host
    synchronisations inside each call; `calls` lists each call's `CountSyncs`."""
    original = getattr(owner, name)
    calls = []

    @functools.wraps(original)
    def counted(*args, **kwargs):
        with CountSyncs(keep_stacks) as syncs:
            out = original(*args, **kwargs)
        calls.append(syncs)
        return out

    setattr(owner, name, counted)
    try:
        yield calls
    finally:
        setattr(owner, name, original)
