"""Rays into Blender: one object for the whole batch against one object per ray.

    python benchmarks/bench_bridge.py [--segments 1000000] [--per-object 500]

The bridge (`odak_blender.blender.add_segments`) writes S segments into one Curves
datablock with `foreach_set` on float32 attributes (positions, radii, a colour per
ray). Against it, one object per ray, timed on a few hundred rays in the same process
and scaled linearly to S (which flatters them: Blender's cost per object grows with
the number of objects in the file, compare the 500- and 2000-ray rows):

- a poly curve object per ray made through `bpy.data` and linked to the scene, bare,
  and with a material of its own carrying the ray's colour (what colouring rays by
  wavelength takes when each ray is an object);
- Odak's own `cylinder_between` (odak/visualize/blender/libblend.py): an operator call
  `bpy.ops.mesh.primitive_cylinder_add` and a new diffuse material per ray.
"""
import argparse
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import bpy  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from odak_blender import blender  # noqa: E402


def one_object_per_ray(starts, ends, colors=None, radius=0.002):
    """The old way: a poly curve object per ray, made through bpy.data and linked to the scene;
    with `colors`, each ray also gets an emission material of its own colour."""
    collection = bpy.context.scene.collection
    colors = [None] * len(starts) if colors is None else colors.tolist()
    for index, (start, end, color) in enumerate(zip(starts.tolist(), ends.tolist(), colors)):
        curve = bpy.data.curves.new(f"ray {index}", type="CURVE")
        curve.dimensions = "3D"
        curve.bevel_depth = radius
        spline = curve.splines.new("POLY")
        spline.points.add(1)
        spline.points[0].co = (*start, 1.0)
        spline.points[1].co = (*end, 1.0)
        if color is not None:
            curve.materials.append(blender.emission_material(color, name=f"ray {index}"))
        collection.objects.link(bpy.data.objects.new(f"ray {index}", curve))


def odak_cylinders(starts, ends, radius=0.002):
    """Odak's cylinder_between, per ray: an operator-made cylinder, rotated, with its own material."""
    for index, (start, end) in enumerate(zip(starts.tolist(), ends.tolist())):
        delta = [b - a for a, b in zip(start, end)]
        length = math.sqrt(sum(d * d for d in delta))
        bpy.ops.mesh.primitive_cylinder_add(radius=radius, depth=length,
                                            location=[a + d / 2 for a, d in zip(start, delta)])
        cylinder = bpy.context.view_layer.objects.active
        cylinder.name = f"ray {index}"
        cylinder.rotation_euler[1] = math.acos(delta[2] / length)
        cylinder.rotation_euler[2] = math.atan2(delta[1], delta[0])
        cylinder.data.materials.append(blender.diffuse_material((0.0, 0.5, 0.0), name="diffuse_texture"))


def best_of(fn, repeats):
    times = []
    for _ in range(repeats):
        blender.empty_scene()
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--segments", type=int, default=1_000_000)
    parser.add_argument("--per-object", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    generator = torch.Generator().manual_seed(0)
    starts = torch.rand(args.segments, 3, generator=generator)
    ends = starts + torch.rand(args.segments, 3, generator=generator)
    wavelength = 380 + 400 * torch.rand(args.segments, generator=generator)

    batch = best_of(lambda: blender.add_segments(starts, ends, values=wavelength, color_by="wavelength"), args.repeats)
    plain = best_of(lambda: blender.add_segments(starts, ends), args.repeats)
    small, large = args.per_object, 4 * args.per_object
    per_small = best_of(lambda: one_object_per_ray(starts[:small], ends[:small]), args.repeats) / small
    per_large = best_of(lambda: one_object_per_ray(starts[:large], ends[:large]), 1) / large
    colors = blender.wavelength_to_rgb(wavelength[:small].numpy())
    per_coloured = best_of(lambda: one_object_per_ray(starts[:small], ends[:small], colors[:small]), args.repeats) / small
    few = max(1, small // 5)
    per_odak = best_of(lambda: odak_cylinders(starts[:few], ends[:few]), 1) / few
    scaled = per_small * args.segments
    rows = [
        (f"one Curves object, {args.segments:,} segments, colour by wavelength", batch, batch / args.segments),
        (f"one Curves object, {args.segments:,} segments, one colour", plain, plain / args.segments),
        (f"one object per ray, {small} rays, scaled to {args.segments:,}", scaled, per_small),
        (f"one object per ray, {large} rays, scaled to {args.segments:,}", per_large * args.segments, per_large),
        (f"one object and material per ray, {small} rays, scaled", per_coloured * args.segments, per_coloured),
        (f"Odak's cylinder_between (operator + material), {few} rays, scaled", per_odak * args.segments, per_odak),
    ]
    print(f"Blender {bpy.app.version_string}, torch {torch.__version__}, numpy {np.__version__}\n")
    print("| method | time for the batch | per ray |\n|---|---|---|")
    for name, total, each in rows:
        print(f"| {name} | {total:.3f} s | {each * 1e9:,.0f} ns |")
    print(f"\nratios against one object: bare object per ray {scaled / plain:,.0f}x (vs one colour), "
          f"object + material per ray {per_coloured * args.segments / batch:,.0f}x (vs colour by wavelength), "
          f"Odak's cylinders {per_odak * args.segments / batch:,.0f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
