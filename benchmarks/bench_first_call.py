"""First call against warm call: what a one-shot script pays once per process.

    python benchmarks/bench_first_call.py [--runs 3] [--warm 5] [--only WORD ...] [--root DIR] [--passive] [--out FILE]

Each case runs in fresh Python processes (`--runs` of them). A process imports torch
(not timed: interpreter start and `import torch` are the same for every script), then
times the project's imports the case needs ("import"), the inputs' construction (not
reported), the first call ("first call") and `--warm` more calls of the same thing
("warm call"). The table gives the best of the processes for the import and the first
call and the best warm call of them all (other processes on a shared machine only add
time), the first call over the warm one, and whether sympy was in `sys.modules` at the
end (torch imports it on the first use of `torch._refs`, e.g. by
`torch.broadcast_shapes`, which costs about 0.4 s).

A warm call of `intersect_w_mesh` reuses the search structure built by the first one
(cached by the triangle tensor), so its first call also holds the Embree or BVH build,
a cost of each new mesh rather than of the process. The `trace` command's case runs
`python -m odak_blender trace` on the built-in default scene (60,000 rays) through
`odak_blender.__main__.main`, its output thrown away; its warm call is the same command
again in the same process (the scene file read again, the detector image and summary
written again).

`--root` times another checkout of the project with the same cases (e.g. an older
commit unpacked by `git archive COMMIT | tar -x -C DIR`), for a before and after.
The machine may be shared: read the ratios, and rerun to compare. When other processes
keep the cores busy, torch's OpenMP threads spin against them and the large cases (the
seed scene, the `trace` command) vary by 10x from one process to the next; `--passive`
runs the children with `OMP_WAIT_POLICY=PASSIVE`, steadier there and slower on a quiet
machine.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_RAYS = ("rays = torch.stack((torch.rand(1000, 3) - 0.5,\n"
         "                     torch.nn.functional.normalize(torch.rand(1000, 3) + torch.tensor([0.0, 0.0, 4.0]), dim=-1)), 1)\n")
_TRIANGLE = "triangle = torch.tensor([[-1.0, -1.0, 5.0], [1.0, -1.0, 5.0], [0.0, 1.0, 5.0]])\n"
_SEED_SCENE = textwrap.dedent("""\
    start, _, _, _ = tools.grid_sample(no=[500, 500], size=[10.0, 10.0], center=[0.0, 0.0, -10.0])
    rays = raytracing.create_ray_from_two_points(start, torch.tensor([0.0, 0.0, 0.0]))
    mesh = raytracing.planar_mesh(size=[10.0, 10.0], number_of_meshes=[40, 40], angles=[0.0, -70.0, 0.0], offset=[-2.0, 0.0, 5.0])
    play = torch.tensor([[[1.0, 0.5, 3.0], [0.0, 0.5, 3.0], [0.5, -0.5, 3.0]]])
    triangles = torch.cat((play, mesh.get_triangles().detach()), 0)
    """)

# name: (the imports timed as "import", the inputs, the call)
CASES = {
    "create_ray_from_two_points": ("from core import raytracing",
                                   "a = torch.rand(1000, 3)\nb = torch.rand(1000, 3) + 5.0\n",
                                   "raytracing.create_ray_from_two_points(a, b)"),
    "propagate_ray": ("from core import raytracing", _RAYS, "raytracing.propagate_ray(rays, 2.0)"),
    "intersect_w_sphere": ("from core import raytracing", _RAYS + "sphere = torch.tensor([0.0, 0.0, 5.0, 1.0])\n",
                           "raytracing.intersect_w_sphere(rays, sphere)"),
    "define_plane": ("from core import raytracing", "", "raytracing.define_plane([0.0, 0.0, 5.0], [10.0, 20.0, 0.0])"),
    "intersect_w_surface": ("from core import raytracing", _RAYS + _TRIANGLE, "raytracing.intersect_w_surface(rays, triangle)"),
    "is_it_on_triangle": ("from core import raytracing", _TRIANGLE + "p = torch.rand(1000, 3) * 2.0 - 1.0\n",
                          "raytracing.is_it_on_triangle(p, triangle)"),
    "intersect_w_triangle": ("from core import raytracing", _RAYS + _TRIANGLE, "raytracing.intersect_w_triangle(rays, triangle)"),
    "refract": ("from core import raytracing",
                _RAYS + "normal = torch.stack((rays[:, 0], torch.tensor([0.0, 0.0, -1.0]).expand(1000, 3)), 1)\n",
                "raytracing.refract(rays, normal, 1.0, 1.5)"),
    "reflect": ("from core import raytracing",
                _RAYS + "normal = torch.stack((rays[:, 0], torch.tensor([0.0, 0.0, -1.0]).expand(1000, 3)), 1)\n",
                "raytracing.reflect(rays, normal)"),
    "intersect_w_mesh, seed render scene (250,000 rays, 3,201 triangles)":
        ("from core import raytracing, tools", _SEED_SCENE, "raytracing.intersect_w_mesh(rays, triangles)"),
    "intersect_w_mesh, torch BVH (1,000 rays, 200 triangles)":
        ("from core import raytracing",
         _RAYS + "mesh = raytracing.planar_mesh(size=[2.0, 2.0], number_of_meshes=[10, 10], offset=[0.0, 0.0, 5.0])\n"
                 "triangles = mesh.get_triangles().detach()\n",
         "raytracing.intersect_w_mesh(rays, triangles, backend='torch')"),
    "planar_mesh.mirror, forward + backward (10 x 10)":
        ("from core import raytracing",
         _RAYS + "mesh = raytracing.planar_mesh(size=[2.0, 2.0], number_of_meshes=[10, 10], offset=[0.0, 0.0, 5.0])\n",
         "mesh.mirror(rays)[0].sum().backward()"),
    "tools.grid_sample": ("from core import tools", "", "tools.grid_sample(no=[100, 100], size=[10.0, 10.0], angles=[10.0, 0.0, 0.0])"),
    "tools.rotate_points": ("from core import tools", "p = torch.rand(1000, 3)\n", "tools.rotate_points(p, angles=[10.0, 20.0, 30.0])"),
    "tools.save_image": ("from core import tools",
                         "import tempfile\nimage = torch.rand(128, 128)\nname = tempfile.mkdtemp() + '/a.png'\n",
                         "tools.save_image(name, image, cmax=1.0)"),
    "materials.glass('N-BK7').index(550)": ("from core import materials", "", "materials.glass('N-BK7').index(550.0)"),
    "core.tracer.trace, a ball lens and a detector (1,000 rays)":
        ("from core.tracer import trace\nfrom core.scene_file import load_scene",
         "import tempfile\nname = tempfile.mkdtemp() + '/s.toml'\nopen(name, 'w').write('''\n"
         "[[source]]\ntype = \"cone\"\nposition = [0.0, 0.0, 0.0]\ndirection = [1.0, 0.0, 0.0]\nhalf_angle = 3.0\n"
         "rays = 1000\nwavelength = 550.0\n[[element]]\nname = \"ball\"\nshape = \"sphere\"\ncenter = [4.0, 0.0, 0.0]\n"
         "radius = 1.0\nmaterial = \"glass\"\nglass = \"N-BK7\"\n[detector]\ncenter = [8.0, 0.0, 0.0]\n"
         "normal = [-1.0, 0.0, 0.0]\nsize = [2.0, 2.0]\nresolution = [64, 64]\n''')\n",
         "trace(load_scene(name))"),
    "`python -m odak_blender trace` (default scene, 60,000 rays)":
        ("from odak_blender.__main__ import main",
         "import contextlib, io, tempfile\nout = tempfile.mkdtemp()\n",
         "with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):\n"
         "    assert main(['trace', '--out', out]) == 0"),
}

_CHILD = """\
import json, sys, time
import torch
clock = time.perf_counter
t0 = clock()
exec(compile({imports!r}, "imports", "exec"))
t1 = clock()
exec(compile({inputs!r}, "inputs", "exec"))
call = compile({call!r}, "call", "exec")
t2 = clock()
exec(call)
t3 = clock()
warm = []
for _ in range({warm}):
    start = clock()
    exec(call)
    warm.append(clock() - start)
print("RESULT " + json.dumps({{"import": t1 - t0, "first": t3 - t2, "warm": warm, "sympy": "sympy" in sys.modules}}))
"""


def run_case(name, warm, root=ROOT, passive=False, python=sys.executable):
    """One fresh process importing the project from `root`: `{import, first, warm [..], sympy}` in seconds."""
    imports, inputs, call = CASES[name]
    code = _CHILD.format(imports=imports, inputs=inputs, call=call, warm=warm)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p))
    if passive:
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    with tempfile.TemporaryDirectory() as folder:
        done = subprocess.run([python, "-c", code], cwd=folder, env=env, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"{name}: the child process failed:\n{done.stderr[-3000:]}")
    line = [s for s in done.stdout.splitlines() if s.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def _time(seconds):
    if seconds < 1e-3:
        return f"{seconds * 1e6:.0f} us"
    return f"{seconds * 1000:.1f} ms" if seconds < 1 else f"{seconds:.2f} s"


def table(results):
    """A Markdown table from `{name: [per-process results]}`."""
    lines = ["| case | import | first call | warm call | first / warm | sympy imported |", "|---|---|---|---|---|---|"]
    for name, runs in results.items():
        imported = min(r["import"] for r in runs)
        first = min(r["first"] for r in runs)
        warm = min(t for r in runs for t in r["warm"])
        sympy = "yes" if any(r["sympy"] for r in runs) else "no"
        ratio = first / warm
        ratio = f"{ratio:,.0f}x" if ratio >= 100 else f"{ratio:.1f}x"
        lines.append(f"| {name} | {_time(imported)} | {_time(first)} | {_time(warm)} | {ratio} | {sympy} |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=3, help="fresh processes per case (default 3)")
    parser.add_argument("--warm", type=int, default=5, help="warm calls per process (default 5)")
    parser.add_argument("--only", nargs="*", default=None, help="cases whose name contains one of these words")
    parser.add_argument("--root", default=ROOT, help="the checkout to import the project from (default: this one)")
    parser.add_argument("--passive", action="store_true", help="run the children with OMP_WAIT_POLICY=PASSIVE")
    parser.add_argument("--out", default=None, help="also write the table to this Markdown file")
    args = parser.parse_args(argv)
    names = [n for n in CASES if args.only is None or any(w in n for w in args.only)]
    results = {}
    for name in names:
        results[name] = [run_case(name, args.warm, os.path.abspath(args.root), args.passive) for _ in range(args.runs)]
        print(f"  {name}: first {_time(min(r['first'] for r in results[name]))}", file=sys.stderr, flush=True)
    import torch

    text = (f"{table(results)}\n\n(torch {torch.__version__}, {os.cpu_count()} CPU cores; best of {args.runs} "
            f"fresh processes, {args.warm} warm calls each{'; OMP_WAIT_POLICY=PASSIVE' if args.passive else ''})")
    print(text)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as stream:
            stream.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
