"""Mesh queries against Mitsuba 3 (issue #14): the project's `Mesh.intersect` and Mitsuba's
`Scene.ray_intersect` (variant `llvm_ad_rgb`) on the same triangles and rays, in one run.

    python benchmarks/bench_mitsuba.py [--mitsuba-python /tmp/mitsuba-venv/bin/python]
                                       [--threads 1|all] [--rounds 3] [--calls 1] [--quick] [--json FILE]
                                       [--cases icosphere,render] [--pairs 0]

Mitsuba runs in its own interpreter (`--mitsuba-python`: a venv with mitsuba 3.9.1, which
brings drjit 1.5.0; nothing is installed here) as a subprocess that waits for orders on
stdin and reads the meshes and rays from .npy files; without it the Mitsuba columns are
left empty. Cases:
  1. an icosphere (`core.geometry.icosphere(7)`, 327,680 triangles) and 1,000,000 rays
     from a sphere of radius 3 aimed within 0.8 of the centre (bench_mesh.py's rays);
  2. the seed's render scene (bench_mesh.py's `render_scene`: 500 x 500 rays, 3,201
     triangles, a soup given to both as vertices and faces 0..3F-1).
Everything is float32 (Embree, under both, is float32). Per case:
  - forward: the nearest hit's distance t and primitive index. The project:
    `Mesh(vertices, faces).intersect(rays)` under torch.no_grad(). Mitsuba:
    `scene.ray_intersect(ray)` (its full surface interaction), then `dr.eval(si.t,
    si.prim_index)`; and `scene.ray_intersect_preliminary(ray)` (t and primitive only).
    The project again with `Mesh.distance(rays)`: t and the face only, as read back
    here (no points, normals or sides).
  - forward + backward, gradient of the sum of t over the hits with respect to the
    vertices. The project: `Mesh(vertices.requires_grad_(), faces).intersect(rays)`, then
    `torch.where(hit.mask, hit.t, 0).sum().backward()`; and the same by `distance`. Mitsuba: `dr.enable_grad` on the
    mesh's vertex positions (`mi.traverse(scene)`, once, so its BVH is not rebuilt in the
    rounds), `scene.ray_intersect(ray)`, `dr.backward(dr.sum(dr.select(si.is_valid(),
    si.t, 0)))`, `dr.eval` of the gradient.
Acceleration structures are built before the timing on both sides, the rays made ahead.

`--threads 1` (the default) pins the whole process, and so Mitsuba's subprocess, to one
CPU before torch is imported (every later thread inherits the mask), and sets
`torch.set_num_threads(1)` and `dr.set_thread_count(1)`: a per-core figure (the project's
Embree query then runs on one thread: `core.accel.embree.cpus()`). `--threads all`: no
pinning, each library's default thread count. Each case is taken `--calls` times in a row
per round, the cases in turn with a rest before each, after a warm-up round (Mitsuba's
kernels are compiled then), the best of `--rounds` kept: read the ratios (project time /
Mitsuba time, < 1: the project is faster). Agreement: the fraction of rays on which both
hit the same primitive (or both miss), and of those, with t within 1e-4 relative.
`--pairs N`: then, per case and pass, N pairs of calls, the project's and Mitsuba's in
turn with no rest, and the median and quartiles of the pairs' ratios: each pair meets the
machine in one state, where the best of blocks of calls may take the two sides' best
from minutes apart (this machine's speed drifts by up to 1.6x).
"""
import argparse
import json
import os
import sys
import tempfile
import time


def _pin(argv):
    """`--threads 1`: one CPU for the whole process, before any library starts a thread."""
    if "--threads=all" in argv or any(a == "--threads" and b == "all" for a, b in zip(argv, argv[1:])):
        return None
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return cpu


PINNED = _pin(sys.argv[1:])

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from core import Mesh, Rays  # noqa: E402
from core.accel import embree_available  # noqa: E402
from core.geometry import icosphere  # noqa: E402
from bench_mesh import render_scene  # noqa: E402
from peer import Peer, rounds  # noqa: E402  (benchmarks/, the script's folder)

REST = 0.2  # seconds between cases: worker threads of the case before stop spinning
# The project's passes (what they call) and the Mitsuba pass each is compared with.
OURS = {"forward": "forward (`intersect`)", "forward, distance": "forward (`distance`: t and index)",
        "forward + backward": "forward + backward (`intersect`)",
        "forward + backward, distance": "forward + backward (`distance`)"}
PASSES = [("forward", "forward", "`ray_intersect`"), ("forward", "forward, preliminary", "`ray_intersect_preliminary`"),
          ("forward, distance", "forward", "`ray_intersect`"),
          ("forward, distance", "forward, preliminary", "`ray_intersect_preliminary`"),
          ("forward + backward", "forward + backward", "`ray_intersect` + `dr.backward`"),
          ("forward + backward, distance", "forward + backward", "`ray_intersect` + `dr.backward`")]

MITSUBA_CHILD = r'''
import json, sys, time
import numpy as np
import drjit as dr
import mitsuba as mi

mi.set_variant("llvm_ad_rgb")
cfg = json.loads(sys.stdin.readline())
if cfg["threads"]:
    dr.set_thread_count(cfg["threads"])
cases = {}


def send(obj):
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def load(name, files):
    v = np.load(files["vertices"]).astype(np.float32)
    f = np.load(files["faces"]).astype(np.uint32)
    o = np.load(files["origin"]).astype(np.float32)
    d = np.load(files["direction"]).astype(np.float32)
    mesh = mi.Mesh(name, v.shape[0], f.shape[0], has_vertex_normals=False, has_vertex_texcoords=False)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(v.ravel())
    params["faces"] = mi.UInt(f.ravel())
    params.update()
    start = time.perf_counter()
    scene = mi.load_dict({"type": "scene", "mesh": mesh})
    build = time.perf_counter() - start
    ray = mi.Ray3f(mi.Point3f(*(mi.Float(np.ascontiguousarray(o[:, i])) for i in range(3))),
                   mi.Vector3f(*(mi.Float(np.ascontiguousarray(d[:, i])) for i in range(3))))
    dr.eval(ray)
    # A second scene of the same mesh whose vertex positions carry gradients.
    gmesh = mi.Mesh(name + "_grad", v.shape[0], f.shape[0], has_vertex_normals=False, has_vertex_texcoords=False)
    gp = mi.traverse(gmesh)
    gp["vertex_positions"] = mi.Float(v.ravel())
    gp["faces"] = mi.UInt(f.ravel())
    gp.update()
    gscene = mi.load_dict({"type": "scene", "mesh": gmesh})
    sp = mi.traverse(gscene)
    key = "mesh.vertex_positions"
    dr.enable_grad(sp[key])
    sp.update()
    cases[name] = dict(scene=scene, ray=ray, gscene=gscene, params=sp, key=key, files=files)
    return build


def forward(c):
    si = c["scene"].ray_intersect(c["ray"])
    dr.eval(si.t, si.prim_index)
    dr.sync_thread()
    return si


def preliminary(c):
    pi = c["scene"].ray_intersect_preliminary(c["ray"])
    dr.eval(pi.t, pi.prim_index)
    dr.sync_thread()
    return pi


def backward(c):
    pos = c["params"][c["key"]]
    dr.set_grad(pos, 0)
    si = c["gscene"].ray_intersect(c["ray"])
    loss = dr.sum(dr.select(si.is_valid(), si.t, 0.0))
    dr.backward(loss)
    g = dr.grad(pos)
    dr.eval(g)
    dr.sync_thread()
    return g


send(dict(mitsuba=mi.__version__, drjit=dr.__version__, variant=mi.variant(), threads=dr.thread_count()))
for line in sys.stdin:
    order = json.loads(line)
    what = order["do"]
    if what == "quit":
        break
    if what == "load":
        send(dict(build_s=load(order["case"], order["files"])))
        continue
    c = cases[order["case"]]
    if what == "save":
        si = forward(c)
        np.save(order["t"], np.array(si.t))
        np.save(order["index"], np.array(si.prim_index).astype(np.int64))
        np.save(order["valid"], np.array(si.is_valid()))
        np.save(order["grad"], np.array(backward(c)).reshape(-1, 3))
        send(dict(ok=True))
        continue
    fn = dict(forward=forward, preliminary=preliminary, backward=backward)[what]
    start = time.perf_counter()
    fn(c)
    send(dict(seconds=time.perf_counter() - start))
'''


class Mitsuba(Peer):
    """Mitsuba in its own interpreter, waiting for orders on stdin."""

    def __init__(self, python, workdir, threads):
        super().__init__("Mitsuba", python, MITSUBA_CHILD, workdir, dict(threads=threads))


def icosphere_case(n):
    v, f = icosphere(7, dtype=torch.float32)
    g = torch.Generator().manual_seed(0)
    o = torch.randn(n, 3, generator=g)
    o = o / o.norm(dim=1, keepdim=True) * 3
    aim = (torch.rand(n, 3, generator=g) * 2 - 1) * 0.8
    d = aim - o
    return v, f, o, d / d.norm(dim=1, keepdim=True)


def render_case(n_side):
    rays, triangles = render_scene()
    if n_side != 500:  # --quick: a coarser grid over the same square
        from core import raytracing, tools
        start_points, _, _, _ = tools.grid_sample(no=[n_side, n_side], size=[10.0, 10.0], center=[0.0, 0.0, -10.0])
        rays = raytracing.create_ray_from_two_points(start_points, torch.tensor([0.0, 0.0, 0.0]))
    v = triangles.reshape(-1, 3).float().contiguous()
    f = torch.arange(v.shape[0]).reshape(-1, 3)
    return v, f, rays[:, 0].float().contiguous(), rays[:, 1].float().contiguous()


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mitsuba-python", default=None, help="an interpreter with mitsuba 3.9.1 installed")
    parser.add_argument("--threads", default="1", choices=["1", "all"], help="one pinned CPU (default) or all")
    parser.add_argument("--rounds", type=int, default=3, help="timed rounds (after one warm-up round)")
    parser.add_argument("--calls", type=int, default=1, help="calls of each case in a row per round (best kept)")
    parser.add_argument("--quick", action="store_true", help="100,000 icosphere rays, a 200 x 200 render grid")
    parser.add_argument("--json", default=None, help="write the figures to this file")
    parser.add_argument("--pairs", type=int, default=0, help="then this many paired calls per pass (project, Mitsuba in turn)")
    parser.add_argument("--cases", default="icosphere,render", help="which cases, comma-separated: icosphere, render")
    args = parser.parse_args()
    cases = args.cases.split(",")
    if not cases or any(c not in ("icosphere", "render") for c in cases):
        parser.error(f"argument --cases: expected icosphere, render or both comma-separated, got {args.cases!r}")
    if args.threads == "1":
        torch.set_num_threads(1)
    threads = torch.get_num_threads()
    report = dict(torch=torch.__version__, torch_threads=threads, pinned_cpu=PINNED, cpus=os.cpu_count(),
                  load_average_start=os.getloadavg(), rounds=args.rounds, calls=args.calls, cases={})
    print(f"torch {torch.__version__}, {threads} torch threads, "
          f"{'pinned to CPU %d' % PINNED if PINNED is not None else 'all CPUs'} of {os.cpu_count()}, "
          f"Embree {'available' if embree_available() else 'missing'}; load average {os.getloadavg()[0]:.2f}", flush=True)

    workdir = tempfile.mkdtemp(prefix="bench_mitsuba_")
    peer = None
    if args.mitsuba_python:
        if os.path.exists(args.mitsuba_python):
            peer = Mitsuba(args.mitsuba_python, workdir, 1 if args.threads == "1" else 0)
            print(f"  Mitsuba {peer.info['mitsuba']} (drjit {peer.info['drjit']}, {peer.info['variant']}, "
                  f"{peer.info['threads']} threads)", flush=True)
            report["mitsuba"] = peer.info
        else:
            print(f"  (no Mitsuba columns: {args.mitsuba_python} not found)")
    try:
        made = {}
        if "icosphere" in cases:
            made["icosphere"] = icosphere_case(100_000 if args.quick else 1_000_000)
        if "render" in cases:
            made["render scene"] = render_case(200 if args.quick else 500)
        fns, meshes = {}, {}
        for name, (v, f, o, d) in made.items():
            files = {}
            for key, value in dict(vertices=v, faces=f, origin=o, direction=d).items():
                files[key] = os.path.join(workdir, f"{name.replace(' ', '_')}_{key}.npy")
                np.save(files[key], value.numpy())
            rays = Rays(o, d)
            mesh = Mesh(v, f)
            start = time.perf_counter()
            mesh.embree()
            build = time.perf_counter() - start
            leaf = v.clone().requires_grad_(True)
            grad_mesh = Mesh(leaf, f)
            grad_mesh.embree()
            info = dict(rays=o.shape[0], triangles=f.shape[0], project_embree_build_s=build)
            if peer:
                info["mitsuba_scene_build_s"] = peer.ask(dict(do="load", case=name, files=files))["build_s"]
            report["cases"][name] = info
            meshes[name] = (mesh, grad_mesh, leaf, rays)

            def forward(mesh=mesh, rays=rays):
                with torch.no_grad():
                    mesh.intersect(rays)

            def forward_backward(grad_mesh=grad_mesh, leaf=leaf, rays=rays):
                leaf.grad = None
                hit = grad_mesh.intersect(rays)
                torch.where(hit.mask, hit.t, 0.0).sum().backward()

            def distance(mesh=mesh, rays=rays):
                with torch.no_grad():
                    mesh.distance(rays)

            def distance_backward(grad_mesh=grad_mesh, leaf=leaf, rays=rays):
                leaf.grad = None
                t, index = grad_mesh.distance(rays)
                torch.where(index >= 0, t, 0.0).sum().backward()

            fns[(name, "forward", "project")] = forward
            fns[(name, "forward + backward", "project")] = forward_backward
            fns[(name, "forward, distance", "project")] = distance
            fns[(name, "forward + backward, distance", "project")] = distance_backward
            if peer:
                for what, label in (("forward", "forward"), ("preliminary", "forward, preliminary"),
                                    ("backward", "forward + backward")):
                    fns[(name, label, "mitsuba")] = (lambda what=what, name=name:
                                                     peer.ask(dict(do=what, case=name))["seconds"])
        best = rounds(fns, max(1, args.rounds), REST, max(1, args.calls))

        print(f"\n| case | pass | project | project rays/s | Mitsuba 3.9.1 llvm_ad_rgb | Mitsuba rays/s | project / Mitsuba |")
        print("|---|---|---|---|---|---|---|")
        for name, info in report["cases"].items():
            m = info["rays"]
            firsts = [p for i, p in enumerate(PASSES) if p[0] not in [q[0] for q in PASSES[:i]]]
            for ours_key, theirs_key, how in PASSES if peer else firsts:
                ours = best[(name, ours_key, "project")]
                theirs = best.get((name, theirs_key, "mitsuba"))
                info[f"project {ours_key} s"] = ours
                if theirs is not None:
                    info[f"mitsuba {theirs_key} s"] = theirs
                label = f"{name} ({info['triangles']:,} triangles, {m:,} rays)"
                their_cells = (f"{theirs * 1e3:.1f} ms ({how})", f"{m / theirs / 1e6:.2f} M", f"**{ours / theirs:.2f}x**") \
                    if theirs is not None else ("-", "-", "-")
                print(f"| {label} | {OURS[ours_key]} | {ours * 1e3:.1f} ms | "
                      f"{m / ours / 1e6:.2f} M | " + " | ".join(their_cells) + " |")

        if peer and args.pairs:
            # Paired: project and Mitsuba called in turn, one call each, `--pairs` times per
            # pass with no rest, so that each pair meets the machine in one state; the
            # median and quartiles of the pairs' ratios (this machine's speed drifts by up to
            # 1.6x from minute to minute, which a best-of-blocks figure does not cancel)
            print(f"\nPaired calls (project / Mitsuba, {args.pairs} pairs per pass: median [quartiles]):")
            for name, info in report["cases"].items():
                for ours_key, theirs_key, _ in PASSES:
                    ours_fn, theirs_fn = fns[(name, ours_key, "project")], fns[(name, theirs_key, "mitsuba")]
                    ratios = []
                    for _ in range(args.pairs):
                        start = time.perf_counter()
                        ours_fn()
                        ours = time.perf_counter() - start
                        ratios.append(ours / theirs_fn())
                    q1, q2, q3 = np.percentile(ratios, [25, 50, 75])
                    info[f"paired {ours_key} / {theirs_key}"] = dict(median=q2, quartiles=(q1, q3), pairs=args.pairs)
                    print(f"  {name}, {OURS[ours_key]} / {theirs_key}: **{q2:.2f}x** [{q1:.2f}, {q3:.2f}]")

        if peer:
            print("\nAgreement (forward, Mitsuba's ray_intersect):")
            for name, (mesh, grad_mesh, leaf, rays) in meshes.items():
                stem = os.path.join(workdir, name.replace(" ", "_"))
                out = dict(t=stem + "_mt_t.npy", index=stem + "_mt_index.npy", valid=stem + "_mt_valid.npy",
                           grad=stem + "_mt_grad.npy")
                peer.ask(dict(do="save", case=name, **out))
                t_m = torch.from_numpy(np.load(out["t"])).double()
                valid = torch.from_numpy(np.load(out["valid"]))
                i_m = torch.where(valid, torch.from_numpy(np.load(out["index"])), -1)
                with torch.no_grad():
                    hit = mesh.intersect(rays)
                i_p, t_p = hit.index, hit.t.double()
                same = i_p == i_m
                both = same & (i_p >= 0)
                close = both & ((t_p - t_m).abs() <= 1e-4 * t_m.abs())
                leaf.grad = None
                hit = grad_mesh.intersect(rays)
                torch.where(hit.mask, hit.t, 0.0).sum().backward()
                g_m = torch.from_numpy(np.load(out["grad"])).double()
                g_p = leaf.grad.double()
                rel = float((g_p - g_m).norm() / g_m.norm())
                # The rays on which the two differ, by kind; the gradient again without the
                # vertices of any face that such a ray hit on either side.
                differ = ~close & ~(same & (i_p < 0))
                tie = differ & (i_p >= 0) & (i_m >= 0) & ((t_p - t_m).abs() <= 1e-4 * t_m.abs())
                kinds = dict(tie_same_t=int(tie.sum()), mitsuba_farther=int((differ & ~tie & (t_m > t_p)).sum()),
                             project_farther=int((differ & ~tie & (t_p > t_m)).sum()))
                faces_off = torch.cat((i_p[differ], i_m[differ]))
                faces_off = faces_off[faces_off >= 0]
                keep = torch.ones(g_p.shape[0], dtype=torch.bool)
                keep[mesh.faces[faces_off].reshape(-1)] = False
                rel_kept = float((g_p - g_m)[keep].norm() / g_m[keep].norm())
                m = i_p.shape[0]
                agree = dict(same_primitive_or_both_miss=float(same.double().mean()), hits_project=int((i_p >= 0).sum()),
                             hits_mitsuba=int((i_m >= 0).sum()), same_primitive_and_t=float((close | (same & (i_p < 0))).double().mean()),
                             worst_t_relative_on_same=float(((t_p - t_m).abs() / t_m.abs())[both].max()) if both.any() else 0.0,
                             gradient_relative_difference=rel, differing_rays=kinds,
                             gradient_relative_difference_elsewhere=rel_kept)
                report["cases"][name]["agreement"] = agree
                print(f"  {name}: same primitive (or both miss) on {100 * agree['same_primitive_or_both_miss']:.4f} % of "
                      f"{m:,} rays ({agree['hits_project']:,} / {agree['hits_mitsuba']:,} hits); and t within 1e-4 relative "
                      f"on {100 * agree['same_primitive_and_t']:.4f} % (worst relative t difference on a shared hit "
                      f"{agree['worst_t_relative_on_same']:.2g})")
                print(f"    the rays that differ: {kinds['tie_same_t']} with the same t (an edge or vertex shared by two "
                      f"faces), {kinds['mitsuba_farther']} where Mitsuba's hit is farther (or the project's only), "
                      f"{kinds['project_farther']} where the project's is farther (or Mitsuba's only)")
                print(f"    vertex gradients differ by {rel:.2g} (relative norm); {rel_kept:.2g} without the vertices of "
                      f"the faces those rays hit")
    finally:
        if peer:
            peer.close()
    report["load_average_end"] = os.getloadavg()
    print(f"\nload average at the start {report['load_average_start'][0]:.2f}, at the end {report['load_average_end'][0]:.2f}")
    if args.json:
        with open(args.json, "w") as stream:
            json.dump(report, stream, indent=2)
    return report


if __name__ == "__main__":
    main()
