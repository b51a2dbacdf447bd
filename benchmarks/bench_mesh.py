"""Meshes at scale (issue #3): speed and memory of intersect_w_mesh, in one run.

    python benchmarks/bench_mesh.py [--quick] [--odak-steps 20] [--loop-triangles 200]

1. The seed's render scene (500 x 500 rays, 3,201 triangles): the seed's per-triangle
   loop (intersect_w_triangle on every triangle, timed on the first few hundred and
   scaled), raw Embree (one `scene.run`, float32, one thread, nothing else) and
   `intersect_w_mesh` (search and the differentiable re-intersection; structures built
   once and timed apart).
2. 1,000,000 rays on a 327,680-triangle icosphere (an icosahedron subdivided 7 times,
   built in torch): raw Embree, `intersect_w_mesh` with Embree, the torch search, and a
   forward plus backward pass with gradients to the vertices.
3. Peak memory of the torch search, 1,000,000 rays against 100,000 triangles, in a
   fresh subprocess: the peak resident set of the process (VmHWM in /proc/self/status,
   which sees torch's allocations, reset just before the search through
   /proc/self/clear_refs; `ru_maxrss` would include the forking parent's peak).
4. The seed's mesh optimization (9 x 9 planar_mesh, AdamW, 100 steps): `mirror` with
   `intersect_w_mesh` against Odak's per-triangle mirror (intersect_w_triangle +
   reflect on every triangle) in the same process.

Times are the best of a few runs, a method and its baseline taken in turn; the machine
may be shared, so read the ratios.
"""
import argparse
import json
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from core import Mesh, Rays, raytracing, tools  # noqa: E402
from core.accel import EmbreeIndex, TorchBVH, embree_available  # noqa: E402
from core.geometry import icosphere  # noqa: E402
from odak_blender.bench import best_time as best, best_times  # noqa: E402


def once(fn):
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def raw_embree(triangles=None, vertices=None, faces=None):
    """A bare robust Embree scene (what EmbreeIndex builds) and its build time."""
    start = time.perf_counter()
    index = EmbreeIndex(vertices, faces) if triangles is None else EmbreeIndex(triangles)
    index.scene  # embreex's scene is built on first use
    return index, time.perf_counter() - start


def render_scene():
    start_points, _, _, _ = tools.grid_sample(no=[500, 500], size=[10.0, 10.0], center=[0.0, 0.0, -10.0])
    rays = raytracing.create_ray_from_two_points(start_points, torch.tensor([0.0, 0.0, 0.0]))
    mesh = raytracing.planar_mesh(size=torch.tensor([10.0, 10.0]), number_of_meshes=torch.tensor([40, 40]),
                                  angles=torch.tensor([0.0, -70.0, 0.0]), offset=torch.tensor([-2.0, 0.0, 5.0]))
    play_button = torch.tensor([[[1.0, 0.5, 3.0], [0.0, 0.5, 3.0], [0.5, -0.5, 3.0]]])
    return rays, torch.cat((play_button, mesh.get_triangles().detach()), dim=0)


def section_render(args, report):
    rays, triangles = render_scene()
    m, count = rays.shape[0], triangles.shape[0]
    colours = torch.rand(count, 3)
    image = torch.zeros(m, 3)

    def loop(k):
        for triangle_id in range(k):
            _, _, _, _, check = raytracing.intersect_w_triangle(rays, triangles[triangle_id])
            check = check.squeeze(0).unsqueeze(-1).repeat(1, 3)
            color = colours[triangle_id].unsqueeze(0).repeat(check.shape[0], 1)
            image[check == True] = color[check == True] * check[check == True]  # noqa: E712 (the seed's loop)

    k = min(args.loop_triangles, count)
    loop_time = once(lambda: loop(k))[0] * count / k
    index, build = raw_embree(triangles)
    o32, d32 = rays[:, 0].contiguous().numpy(), rays[:, 1].contiguous().numpy()
    intersect_w_mesh = raytracing.intersect_w_mesh
    # Taken in turn, 30 times each: the ratio holds on a machine whose speed drifts.
    times = best_times({"raw": lambda: index.scene.run(o32, d32, output=1), "ours": lambda: intersect_w_mesh(rays, triangles)}, 30)
    raw, ours = times["raw"], times["ours"]
    torch_build = once(lambda: TorchBVH(triangles))[0]
    torch_search = best(lambda: intersect_w_mesh(rays, triangles, backend="torch"), 2)
    report["render"] = dict(rays=m, triangles=count, loop_s=loop_time, loop_measured_triangles=k, embree_build_s=build,
                            raw_embree_s=raw, intersect_w_mesh_s=ours, torch_bvh_build_s=torch_build,
                            torch_search_s=torch_search, speedup_vs_loop=loop_time / ours, ratio_to_raw_embree=ours / raw)
    print(f"\n1. Seed render scene: {m:,} rays, {count:,} triangles")
    print(f"   per-triangle loop (intersect_w_triangle x {count}, timed on {k}, scaled): {loop_time:10.3f} s")
    print(f"   raw Embree (scene.run, float32, 1 thread):                   {raw * 1e3:10.1f} ms   (build {build * 1e3:.1f} ms)")
    print(f"   intersect_w_mesh (Embree + differentiable re-intersection):  {ours * 1e3:10.1f} ms")
    print(f"   intersect_w_mesh, backend='torch' (BVH build {torch_build * 1e3:.0f} ms apart):  {torch_search * 1e3:10.1f} ms")
    print(f"   -> {loop_time / ours:,.0f}x faster than the per-triangle loop; {ours / raw:.2f}x raw Embree's time")


def section_icosphere(args, report):
    n = 100_000 if args.quick else 1_000_000
    start = time.perf_counter()
    v, f = icosphere(7)
    made = time.perf_counter() - start
    g = torch.Generator().manual_seed(0)
    o = torch.randn(n, 3, generator=g)
    o = o / o.norm(dim=1, keepdim=True) * 3
    aim = (torch.rand(n, 3, generator=g) * 2 - 1) * 0.8
    d = aim - o
    d = d / d.norm(dim=1, keepdim=True)
    rays = Rays(o, d)
    index, build = raw_embree(vertices=v, faces=f)
    o32, d32 = o.numpy(), d.numpy()
    mesh = Mesh(v, f)
    embree_build = once(mesh.embree)[0]
    with torch.no_grad():
        times = best_times({"raw": lambda: index.scene.run(o32, d32, output=1), "ours": lambda: mesh.intersect(rays)}, 5)
        raw, ours = times["raw"], times["ours"]
        bvh_build = once(mesh.bvh)[0]
        torch_search = best(lambda: mesh.intersect(rays, backend="torch"), 1)
        a = mesh.intersect(rays).index
        b = mesh.intersect(rays, backend="torch").index
    leaf = v.clone().requires_grad_(True)
    grad_mesh = Mesh(leaf, f)
    grad_mesh.embree()

    def forward_backward(backend):
        leaf.grad = None
        hit = grad_mesh.intersect(rays, backend=backend)
        (torch.where(hit.mask, hit.t, 0.0).sum() + hit.point.sum()).backward()

    fb = best(lambda: forward_backward("embree" if embree_available() else "torch"), 3)
    fb_torch = best(lambda: forward_backward("torch"), 1)
    report["icosphere"] = dict(rays=n, triangles=f.shape[0], build_icosphere_s=made, raw_embree_build_s=build,
                               raw_embree_s=raw, mesh_embree_build_s=embree_build, intersect_s=ours,
                               torch_bvh_build_s=bvh_build, torch_search_s=torch_search, forward_backward_s=fb,
                               forward_backward_torch_s=fb_torch, agree=float((a == b).double().mean()),
                               ratio_to_raw_embree=ours / raw)
    print(f"\n2. Icosphere, subdivision 7: {f.shape[0]:,} triangles (made in {made * 1e3:.0f} ms), {n:,} rays from outside")
    print(f"   raw Embree (scene.run, float32, 1 thread):                   {raw:8.3f} s   (build {build:.3f} s)")
    print(f"   Mesh.intersect, Embree + re-intersection:                    {ours:8.3f} s   -> {ours / raw:.2f}x raw Embree")
    print(f"   Mesh.intersect, torch BVH search + re-intersection:          {torch_search:8.3f} s   (BVH build {bvh_build:.3f} s)")
    print(f"   forward + backward, gradients to the vertices (Embree):      {fb:8.3f} s")
    print(f"   forward + backward, gradients to the vertices (torch BVH):   {fb_torch:8.3f} s")
    print(f"   Embree and torch search pick the same triangle for {100 * float((a == b).double().mean()):.4f} % of the rays")


MEMORY_CHILD = r"""
import json, resource, sys, time, torch


def status(field):
    # Peak (VmHWM) and current (VmRSS) resident set of this process, KiB. VmHWM starts
    # afresh at exec (ru_maxrss would carry the forking parent's peak).
    with open("/proc/self/status") as stream:
        for line in stream:
            if line.startswith(field + ":"):
                return int(line.split()[1])


def reset_peak():
    with open("/proc/self/clear_refs", "w") as stream:  # "5": reset VmHWM to VmRSS
        stream.write("5")


sys.path.insert(0, sys.argv[1])
from core.accel import TorchBVH
n, count = int(sys.argv[2]), int(sys.argv[3])
out = dict(imported_kib=status("VmHWM"))
g = torch.Generator().manual_seed(0)
centre = torch.rand(count, 1, 3, generator=g)
triangles = centre + 0.01 * torch.randn(count, 3, 3, generator=g)
o = torch.randn(n, 3, generator=g); o = o / o.norm(dim=1, keepdim=True) * 3 + 0.5
d = torch.rand(n, 3, generator=g) - o; d = d / d.norm(dim=1, keepdim=True)
out["data_kib"] = status("VmRSS")
start = time.perf_counter()
bvh = TorchBVH(triangles)
out["build_s"] = time.perf_counter() - start
out["built_peak_kib"] = status("VmHWM")
out["before_search_kib"] = status("VmRSS")
reset_peak()
start = time.perf_counter()
index = bvh.search(o, d)
out["search_s"] = time.perf_counter() - start
out["search_peak_kib"] = status("VmHWM")
out["hits"] = int((index >= 0).sum())
out["ru_maxrss_kib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps(out))
"""


def section_memory(args, report):
    n = 200_000 if args.quick else 1_000_000
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run([sys.executable, "-c", MEMORY_CHILD, root, str(n), "100000"], capture_output=True, text=True, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    report["memory"] = dict(rays=n, triangles=100_000, **result)
    mib = lambda key: result[key] / 1024
    print(f"\n3. Torch search memory: {n:,} rays against 100,000 triangles (random soup), in a fresh subprocess")
    print(f"   resident set (/proc/self/status): peak {mib('imported_kib'):.0f} MiB after importing torch and core, "
          f"{mib('data_kib'):.0f} MiB with the rays and triangles, peak {mib('built_peak_kib'):.0f} MiB through the BVH "
          f"build ({result['build_s']:.2f} s), {mib('before_search_kib'):.0f} MiB before the search")
    print(f"   peak during the search (VmHWM, reset just before it): {mib('search_peak_kib'):.0f} MiB for the whole process, "
          f"{mib('search_peak_kib') - mib('before_search_kib'):.0f} MiB above what it held before "
          f"({result['search_s']:.2f} s, {result['hits']:,} hits)")


def odak_style_mirror(mesh, rays):
    """Odak's planar_mesh.mirror: every triangle visited, every hit kept."""
    triangles = mesh.get_triangles()
    reflected_rays = torch.empty((0, 2, 3), requires_grad=True)
    reflected_normals = torch.empty((0, 2, 3), requires_grad=True)
    for triangle in triangles:
        _, _, intersecting_rays, intersecting_normals, check = raytracing.intersect_w_triangle(rays, triangle)
        triangle_reflected_rays = raytracing.reflect(intersecting_rays, intersecting_normals)
        if triangle_reflected_rays.shape[0] > 0:
            reflected_rays = torch.cat((reflected_rays, triangle_reflected_rays))
            reflected_normals = torch.cat((reflected_normals, intersecting_normals))
    return reflected_rays, reflected_normals


def optimize(steps, mirror):
    final_target = torch.tensor([-2.0, -2.0, 10.0])
    final_surface = raytracing.define_plane(point=final_target)
    mesh = raytracing.planar_mesh(size=torch.tensor([1.1, 1.1]), number_of_meshes=torch.tensor([9, 9]))
    start_points, _, _, _ = tools.grid_sample(no=[11, 11], size=[1.0, 1.0], center=[2.0, 2.0, 10.0])
    end_points, _, _, _ = tools.grid_sample(no=[11, 11], size=[1.0, 1.0], center=[0.0, 0.0, 0.0])
    loss_function = torch.nn.MSELoss(reduction="sum")
    optimizer = torch.optim.AdamW([mesh.heights], lr=2e-3)
    rays = raytracing.create_ray_from_two_points(start_points, end_points)
    losses = []
    start = time.perf_counter()
    for _ in range(steps):
        optimizer.zero_grad()
        reflected_rays, _ = mirror(mesh, rays)
        final_normals, _ = raytracing.intersect_w_surface(reflected_rays, final_surface)
        final_points = final_normals[:, 0]
        loss = loss_function(final_points, final_target.repeat(final_points.shape[0], 1))
        loss.backward(retain_graph=True)
        optimizer.step()
        losses.append(loss.item())
    return time.perf_counter() - start, losses


def section_optimization(args, report):
    ours, losses = optimize(100, lambda mesh, rays: mesh.mirror(rays))
    steps = 100 if args.odak_steps >= 100 else args.odak_steps
    odak, odak_losses = optimize(steps, odak_style_mirror)
    odak_100 = odak * 100 / steps
    report["optimization"] = dict(steps=100, ours_s=ours, odak_style_s=odak_100, odak_steps_measured=steps,
                                  ratio=odak_100 / ours, loss_first=losses[0], loss_last=losses[-1],
                                  reduction=losses[0] / losses[-1], odak_loss_first=odak_losses[0])
    print("\n4. Seed mesh optimization, 9 x 9 planar_mesh, 100 AdamW steps")
    print(f"   mirror with intersect_w_mesh:                               {ours:8.3f} s  "
          f"(loss {losses[0]:.4g} -> {losses[-1]:.4g}, {losses[0] / losses[-1]:.0f}x lower)")
    print(f"   Odak's per-triangle mirror (intersect_w_triangle + reflect): {odak_100:8.3f} s  "
          f"({'measured' if steps == 100 else f'{steps} steps measured, scaled'}; first loss {odak_losses[0]:.4g})")
    print(f"   -> {odak_100 / ours:.1f}x faster")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer rays in sections 2 and 3")
    parser.add_argument("--odak-steps", type=int, default=20, help="steps of the per-triangle optimization to time (scaled to 100)")
    parser.add_argument("--loop-triangles", type=int, default=200, help="triangles of the render loop to time (scaled)")
    parser.add_argument("--json", help="also write the figures to this file")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} CPUs, "
          f"Embree {'available' if embree_available() else 'missing'}")
    report = {}
    section_render(args, report)
    section_icosphere(args, report)
    section_memory(args, report)
    section_optimization(args, report)
    if args.json:
        with open(args.json, "w") as stream:
            json.dump(report, stream, indent=2)
    return report


if __name__ == "__main__":
    main()
