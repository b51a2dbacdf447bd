"""Run by tests/test_distributed.py under torchrun (2 processes, gloo): sharded traces against
the one-process trace each rank also runs. Writes the measured figures as JSON to argv[1]
(rank 0) and argv[1].RANK (the others)."""
import json
import sys

import torch

from core import distributed
from core.detector import Detector
from core.elements import Element
from core.scene import Scene
from core.scene_file import load_scene
from core.sources import CollimatedSource
from core.surfaces import Sphere
from core.tracer import trace
from odak_blender.pipeline import builtin_scenes

F64 = torch.float64


def relative(a, b):
    return float((a - b).abs().max() / b.abs().max().clamp(min=1e-300))


def ball(x, radius):
    """A ball lens at (x, 0, 0) of `radius` before a detector (both may require grad)."""
    zero = torch.zeros((), dtype=F64)
    detector = Detector([0.0, 0.0, 2.0], [0.0, 0.0, -1.0], (3.0, 3.0), (64, 64))
    return Scene([CollimatedSource([0.0, 0.0, -3.0], [0.0, 0.0, 1.0], size=(0.6, 0.6), rays=1001)],
                 [Element("ball", Sphere(torch.stack((x, zero, zero)), radius), "refract", 1.5)], detector=detector)


def centroid(image):
    columns = torch.arange(image.shape[1], dtype=F64)
    return (image.sum(0) * columns).sum() / image.sum()


def main(path):
    rank, world = distributed.init()
    out = {"rank": rank, "world": world}

    # A coherent scene: the Huygens field of the double slit, summed over the ranks' samples.
    slit = load_scene(builtin_scenes()["double-slit"])
    for source in slit.sources:
        source.set_count(6000)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (so few rays alias; the same sum either way)
        one = trace(slit)
        two = distributed.trace(slit)
    out["coherent_field"] = relative(two.field, one.field)
    out["coherent_image"] = relative(two.image, one.image)
    out["coherent_method"] = two.stats["field"]
    out["coherent_samples"] = [one.stats["huygens_samples"], two.stats["huygens_samples"]]

    # The same with binning (the detector's own complex sums).
    slit.detector.field = "binning"
    one, two = trace(slit), distributed.trace(slit)
    out["binning_field"] = relative(two.field, one.field)

    # Kept paths come back to rank 0: the same segments as one process.
    achromat = load_scene(builtin_scenes()["achromat"])
    for source in achromat.sources:
        source.set_count(1500)
    keep = achromat.drawn_rays(40)
    one = trace(achromat, keep_paths=keep, dtype=F64)
    two = distributed.trace(achromat, keep_paths=keep, dtype=F64)
    out["spectral_keys"] = [sorted(one.spectral), sorted(two.spectral)]
    out["spectral"] = max(relative(two.spectral[w], one.spectral[w]) for w in one.spectral)
    out["paths_on_this_rank"] = two.paths is not None
    if two.paths is not None:
        rows = lambda p: sorted(zip(p.ray.tolist(), p.start.flatten().tolist()[::3], p.end.flatten().tolist()[::3]))
        out["paths"] = [len(one.paths), len(two.paths)]
        out["paths_same"] = rows(one.paths) == rows(two.paths)
        out["paths_power"] = relative(two.paths.power.sort().values, one.paths.power.sort().values)

    # Gradients: a loss on every rank from the summed image, backward, the parameters'
    # gradients added up over the ranks: those of one process.
    grads = []
    for sharded in (False, True):
        x = torch.tensor(0.05, dtype=F64, requires_grad=True)
        radius = torch.tensor(1.0, dtype=F64, requires_grad=True)
        image = (distributed.trace if sharded else trace)(ball(x, radius), dtype=F64).image
        loss = centroid(image) + (image ** 2).sum()
        loss.backward()
        if sharded:
            distributed.all_reduce_grads([x, radius])
        grads.append([float(x.grad), float(radius.grad), float(loss.detach())])
    out["gradients"] = grads

    # A data-parallel step: every rank steps its own copy alike.
    x = torch.tensor(0.05, dtype=F64, requires_grad=True)
    optimizer = torch.optim.SGD([x], lr=0.01)
    for _ in range(2):
        optimizer.zero_grad()
        centroid(distributed.trace(ball(x, torch.tensor(1.0, dtype=F64)), dtype=F64).image).backward()
        distributed.all_reduce_grads([x])
        optimizer.step()
    out["stepped"] = float(x.detach())

    # The Fresnel roulette: each rank draws from its own seed; the balance still closes.
    ghost = load_scene(builtin_scenes()["achromat"])
    for source in ghost.sources:
        source.set_count(2000)
    ghost.fresnel = True
    two = distributed.trace(ghost, dtype=F64)
    out["roulette_balance"] = two.stats["power_balance_error"]
    out["roulette_rays"], out["roulette_emitted"] = two.stats["rays"], ghost.ray_count()
    ghost.fresnel_mode = "weight"
    one, two = trace(ghost, dtype=F64), distributed.trace(ghost, dtype=F64)
    out["weight_image"] = relative(two.image, one.image)
    out["weight_counts"] = [{k: v for k, v in r.stats.items() if k.endswith("_rays")} for r in (one, two)]

    with open(path if rank == 0 else f"{path}.{rank}", "w") as stream:
        json.dump(out, stream)
    distributed.close()


if __name__ == "__main__":
    main(sys.argv[1])
