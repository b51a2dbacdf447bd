"""Sharded traces: one scene's rays over several processes, on one machine or several, with
`torch.distributed` (gloo on the CPU, NCCL on CUDA) as `torchrun` launches them.

Each process (rank r of W) traces its share of the rays, the ids `shard(m, r, W)` of the m
that the sources emit one after another (`core.tracer.trace(..., span=...)`, streamed chunk
by chunk as ever); then the detector's images (per wavelength) and the statistics are summed
over the ranks (maxima for bounces, residual and time), a coherent trace's complex fields
likewise (each rank's field is a linear sum over its own rays or Huygens samples, so the sum
is the one-process field) and the kept paths are gathered on rank 0. Every rank gets the same
image, fields and statistics: to the rounding of the sums, those of one process.

Gradients: the sums over the ranks are autograd-aware (`all_reduce_sum`: the gradient of
each rank's share of a sum is the sum's), so a loss computed on every rank from the summed
image backpropagates into that rank's share of the rays; `all_reduce_grads` then adds the
shares' gradients of the parameters over the ranks (what DDP does), and every rank steps its
copy of the optimizer alike: data-parallel optimization.

The Fresnel roulette (`fresnel = true`, `fresnel_mode = "roulette"`) draws from a generator
seeded per trace: each rank draws from its own seed (the scene's, mixed with its rank), so a
sharded roulette trace is an equally valid sample but not the one-process trace; the weight
mode (and a coherent trace, which weights) is deterministic and agrees.
"""
import copy
import os
import time

import torch
import torch.distributed as dist

from . import tracer as _tracer

_SUMMED = ("rays", "huygens_samples")  # with every "..._power" and "..._rays" statistic
_MAXED = ("bounces", "max_surface_residual", "threads")


def launched():
    """True where this process is one of several that a launcher (torchrun) started: the
    environment gives a WORLD_SIZE above 1."""
    try:
        return int(os.environ.get("WORLD_SIZE", "1")) > 1
    except ValueError:
        return False


def init(backend=None):
    """Join the process group the environment describes (torchrun's RANK, WORLD_SIZE,
    MASTER_ADDR, MASTER_PORT), unless joined already; returns `(rank, world size)`.
    `backend`: default gloo, with NCCL for CUDA tensors where CUDA is available (each
    process then on the GPU of its LOCAL_RANK)."""
    if not dist.is_available():
        raise RuntimeError("torch.distributed: not available in this build of torch")
    if not dist.is_initialized():
        cuda = torch.cuda.is_available()
        if backend is None:
            backend = "cpu:gloo,cuda:nccl" if cuda else "gloo"
        if cuda and "LOCAL_RANK" in os.environ:
            torch.cuda.set_device(int(os.environ["LOCAL_RANK"]))
        dist.init_process_group(backend)
    return dist.get_rank(), dist.get_world_size()


def close():
    """Leave the process group (where one was joined)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def active(group=None):
    """True where a process group of more than one process is joined."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size(group) > 1


def rank(group=None):
    """This process's rank in the process group (0 where none is joined)."""
    return dist.get_rank(group) if dist.is_available() and dist.is_initialized() else 0


def shard(count, rank, world):
    """The rays `(start, stop)` of rank `rank` of `world` among `count`: contiguous shares,
    as even as integers allow."""
    if not 0 <= rank < world:
        raise ValueError(f"rank: expected 0 <= rank < {world}, got {rank}")
    return count * rank // world, count * (rank + 1) // world


def agree(ok=True, group=None):
    """True where every rank says `ok` (each rank calls it once, at the same point): a rank that
    failed before a collective step says False, and the others stop instead of waiting on it.
    One process: `ok`."""
    if not active(group):
        return bool(ok)
    flag = torch.tensor([1 if ok else 0], dtype=torch.int64)
    if dist.get_backend(group) == "nccl":
        flag = flag.cuda()
    dist.all_reduce(flag, op=dist.ReduceOp.MIN, group=group)
    return bool(flag.item())


class _SumOverRanks(torch.autograd.Function):
    """The sum of a tensor over the ranks; backward: the sum's gradient is each share's."""

    @staticmethod
    def forward(ctx, tensor, group):
        out = tensor.detach().clone(memory_format=torch.contiguous_format)
        dist.all_reduce(out, op=dist.ReduceOp.SUM, group=group)
        return out

    @staticmethod
    def backward(ctx, grad):
        return grad, None


def all_reduce_sum(tensor, group=None):
    """The sum of `tensor` over the ranks (every rank gets it), differentiable: the gradient
    reaching each rank's `tensor` is the gradient of the sum (each rank computes the same loss
    from the sum; `all_reduce_grads` then adds up the parameters' gradients). Complex tensors
    are summed as their real and imaginary parts. One process: `tensor` itself."""
    if not active(group):
        return tensor
    if tensor.is_complex():
        return torch.view_as_complex(_SumOverRanks.apply(torch.view_as_real(tensor), group))
    return _SumOverRanks.apply(tensor, group)


def all_reduce_grads(parameters, group=None):
    """Add up the gradients (`.grad`) of `parameters` over the ranks, in place (a missing one
    counts as zeros: a rank whose rays never met the parameter): after `loss.backward()` of a
    sharded trace, before the optimizer's step. Every rank passes the same parameters in the
    same order. Returns the parameters as a list."""
    parameters = [p for p in parameters]
    if not active(group):
        return parameters
    for p in parameters:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        dist.all_reduce(p.grad, op=dist.ReduceOp.SUM, group=group)
    return parameters


def _rank_seed(seed, rank):
    """A roulette seed of its own for each rank (rank 0 keeps the scene's)."""
    return (int(seed) + 0x9E3779B97F4A7C15 * rank) % (2 ** 63)


def trace(scene, rays=None, keep_paths=0, dtype=None, device="cpu", group=None, **options):
    """`core.tracer.trace` of `scene` (or of the given `rays`, the same on every rank) sharded
    over the ranks of the process group (`group`, default the world; every rank calls it with
    the same arguments): each rank traces its `shard` of the rays, and every rank returns the
    whole trace's `TraceResult`: the images, spectral images and coherent fields summed over
    the ranks (differentiably, `all_reduce_sum`), the statistics summed (counts and powers),
    maximal (bounces, residual, threads, seconds) and recomputed (power balance, image power),
    with `stats["processes"]` the number of ranks. Kept paths (`keep_paths`, the same ray ids
    as one process) are gathered on the group's first rank, one rank's segments after
    another's (detached; None on the other ranks). `options`: `trace`'s other keywords
    (`chunk`, `memory`, `progress` (the rank's own share), `threads`, `escape_length`).
    Without a process group of several, the plain `trace`."""
    if "span" in options:
        raise ValueError("span: given by the sharding (core.distributed.shard); trace it with core.tracer.trace")
    if not active(group):
        return _tracer.trace(scene, rays, keep_paths, dtype, device, **options)
    clock = time.perf_counter()
    rank, world = dist.get_rank(group), dist.get_world_size(group)
    count = scene.ray_count() if rays is None else len(rays)
    if scene.fresnel and not scene.coherent and getattr(scene, "fresnel_mode", "roulette") == "roulette" and rank:
        scene = copy.copy(scene)
        scene.seed = _rank_seed(scene.seed, rank)
    result = _tracer.trace(scene, rays, keep_paths, dtype, device, span=shard(count, rank, world), **options)
    return _combine(result, group, rank, world, clock, device)


def _combine(result, group, rank, world, clock, device):
    """The whole trace's result from each rank's share (`trace`)."""
    images, keys, fields = None, None, result.fields
    if fields is not None:
        keys = list(fields)
        summed = all_reduce_sum(torch.stack([fields[k] for k in keys]), group)
        fields = dict(zip(keys, summed.unbind(0)))
        images = summed.real ** 2 + summed.imag ** 2
    elif result.image is not None:
        if result.spectral is not None:
            keys = list(result.spectral)
            images = torch.stack([result.spectral[k] for k in keys])
        else:
            images = result.image.unsqueeze(0)
        images = all_reduce_sum(images, group)
    image = spectral = None
    if images is not None:
        if images.shape[0] > 1:
            spectral = dict(zip(keys, images.unbind(0)))
        image = images.sum(0)
    where = image.device if image is not None else torch.device(device)
    stats = _combine_stats(result.stats, group, where)
    stats["processes"] = world
    if image is not None:
        stats["image_power"] = float(image.sum().detach())
    paths = result.paths
    if paths is not None:
        paths = _gather_paths(paths, group, rank, world)
    stats["seconds"] = max(stats["seconds"], time.perf_counter() - clock)
    return _tracer.TraceResult(image, paths, stats, spectral, fields)


def _combine_stats(stats, group, device):
    stats = dict(stats)
    number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
    summed = [k for k, v in stats.items() if number(v) and k != "image_power"
              and (k in _SUMMED or k.endswith("_power") or k.endswith("_rays"))]
    maxed = [k for k in _MAXED + ("seconds",) if k in stats and number(stats[k])]
    for keys, op in ((summed, dist.ReduceOp.SUM), (maxed, dist.ReduceOp.MAX)):
        if not keys:
            continue
        values = torch.tensor([float(stats[k]) for k in keys], dtype=torch.float64, device=device)
        dist.all_reduce(values, op=op, group=group)
        for k, v in zip(keys, values.tolist()):
            stats[k] = int(round(v)) if isinstance(stats[k], int) else v
    emitted = stats["emitted_power"]
    lost = sum(stats[f"{k}_power"] for k in _tracer.ACCOUNTS)
    stats["power_balance_error"] = abs(emitted - lost) / max(emitted, 1e-30)
    return stats


def _gather_paths(paths, group, rank, world):
    """Every rank's kept segments on the group's first rank (None on the others)."""
    fields = ("start", "end", "power", "ray", "wavelength")
    device = paths.start.device
    mine = {name: None if getattr(paths, name) is None else getattr(paths, name).detach().cpu() for name in fields}
    first = 0 if group is None else dist.get_global_rank(group, 0)
    gathered = [None] * world if rank == 0 else None
    dist.gather_object(mine, gathered, dst=first, group=group)
    if rank != 0:
        return None
    shares = [g for g in gathered if g["ray"].numel()] or gathered[:1]  # (an empty share has no wavelengths)
    cat = lambda name: (None if any(g[name] is None for g in shares)
                        else torch.cat([g[name] for g in shares]).to(device))
    return _tracer.Paths(cat("start"), cat("end"), cat("power"), cat("ray"), wavelength=cat("wavelength"))
