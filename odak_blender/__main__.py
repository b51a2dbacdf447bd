"""Command line: `python -m odak_blender COMMAND`.

  render  trace a scene in the core, build it in Blender and render it with Cycles
  trace   the same without Blender: detector image and summary
  blend   write scenes as .blend files with their Cycles settings, unrendered (render farm jobs)
  scenes  list the built-in scenes
  bench   error against run time of the core's methods (no Blender needed)
  caustic design a glass slab whose light draws a target picture (no Blender needed)
  addon   `addon build`: the Blender extension zip (see addon/README.md)
"""
import argparse
import math
import sys


def _bench(args):
    from core.tools import write_atomic
    from . import bench

    text = bench.report(quick=args.quick, mesh=not args.no_mesh)
    print(text)
    if args.out:
        write_atomic(args.out, text.encode())
        print(f"written to {args.out}")
    return 0


def _caustic(args):
    from .caustic import run
    from .caustic_targets import TargetError, describe
    from .pipeline import OutputError

    if args.targets:
        print("\n".join(describe()))
        return 0
    if args.target is None:
        sys.stderr.write("error: TARGET: missing (an image file or a built-in target; --targets lists them)\n")
        return 1
    try:
        run(args.target, out=args.out, size=args.size, steps=args.steps, rays=args.rays, grid=args.grid,
            lens_size=args.lens_size, distance=args.distance, glass=args.glass, thickness=args.thickness, seed=args.seed,
            init=args.init, step_pixels=args.step, refine=args.refine, exit_on_interrupt=True)
    except (TargetError, OutputError, ValueError) as error:
        sys.stderr.write(f"error: {error}\n")
        return 1
    return 0


def _number(text):
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not value > 0 or math.isinf(value):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def _resolution(text):
    """WIDTHxHEIGHT, both integers >= 1 (argparse names the option in front of the message)."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 640x480, got {text!r}") from None
    if width < 1 or height < 1:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT with both sizes >= 1, got {text!r}")
    return width, height


def _integer(text, low):
    """An integer >= `low` from the command line (argparse names the option in front of the message)."""
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or value < low:
        raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}")
    return value


def _positive(text):
    return _integer(text, 1)


def _non_negative(text):
    return _integer(text, 0)


def _trace_or_render(args):
    from core.scene_file import SceneFileError
    from . import pipeline

    try:
        pipeline.run(args.scene, out=args.out, samples=getattr(args, "samples", None),
                     resolution=getattr(args, "resolution", None), draw_rays=getattr(args, "draw_rays", None),
                     render=args.command == "render", rays=args.rays, exit_on_interrupt=True, memory=args.memory,
                     threads=args.threads, dtype=_dtype(args.dtype), blend_only=getattr(args, "blend_only", False),
                     image_npy=args.image_npy, device=args.device)
    except (SceneFileError, ValueError) as error:  # pipeline.OutputError is a ValueError
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


def _dtype(name):
    """The torch dtype of a --dtype (None: the trace's default)."""
    if name is None:
        return None
    import torch

    return getattr(torch, name)


def _blend(args):
    """`blend SCENE...`: each scene's .blend (and detector.png, summary.json) in --out/NAME."""
    import os

    from core.scene_file import SceneFileError
    from . import pipeline

    names = [os.path.splitext(os.path.basename(pipeline.resolve_scene(s)))[0] for s in args.scenes]
    if len(set(names)) != len(names):
        print(f"error: SCENE: two scenes would write the same folder (names {', '.join(names)})", file=sys.stderr)
        return 1
    from core import distributed

    joined = distributed.launched() and not distributed.active()  # (one process group for all the scenes)
    if joined:
        distributed.init()
    try:
        return _blend_each(args, names)
    finally:
        if joined:
            distributed.close()


def _blend_each(args, names):
    import os

    from core.scene_file import SceneFileError
    from . import pipeline

    for scene, name in zip(args.scenes, names):
        try:
            summary = pipeline.run(scene, out=os.path.join(args.out, name), samples=args.samples, resolution=args.resolution,
                         draw_rays=args.draw_rays, render=True, rays=args.rays, exit_on_interrupt=True,
                         memory=args.memory, threads=args.threads, dtype=_dtype(args.dtype), blend_only=True,
                         device=args.device)
        except (SceneFileError, ValueError) as error:
            print(f"error: {error}", file=sys.stderr)
            return 1
        if summary.get("stats") is None:  # another rank of a sharded run stopped: so do the others
            return 1
    return 0


def _scenes(args):
    from core.scene_file import load_scene
    from . import pipeline

    for name, path in pipeline.builtin_scenes().items():
        scene = load_scene(path)
        rays = sum(s.count for s in scene.sources)
        print(f"{name:<12} {scene.name}: {len(scene.sources)} source(s), {rays:,} rays, {len(scene.elements)} element(s)"
              f"{', detector' if scene.detector else ''}{', camera' if scene.camera else ''}   ({path})")
    return 0


def _device(text):
    """A trace device torch can use here (argparse names the option in front of the message)."""
    from core.tracer import check_device

    try:
        return str(check_device(text))
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error).split(": ", 1)[-1]) from None


def _threads(text):
    if text in ("auto", "torch"):
        return None if text == "torch" else text
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected 'auto', 'torch' or an integer >= 1, got {text!r}")
    return value


def _bytes(text):
    units = {"": 1, "b": 1, "kb": 1e3, "mb": 1e6, "gb": 1e9, "kib": 2 ** 10, "mib": 2 ** 20, "gib": 2 ** 30}
    number = text.strip().lower().rstrip("kmgib")
    unit = text.strip().lower()[len(number):]
    try:
        value = float(number) * units[unit]
    except (ValueError, KeyError):
        raise argparse.ArgumentTypeError(f"expected a size such as 2GB, 500MB or 2e9 (bytes), got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a size > 0, got {text!r}")
    return value


def parser():
    top = argparse.ArgumentParser(prog="python -m odak_blender", description="odak-blender: differentiable raytracing in PyTorch with Blender as its eye")
    commands = top.add_subparsers(dest="command", metavar="COMMAND")
    for name in ("render", "trace", "blend"):
        blurb = {"render": "trace a scene in the core, build it in Blender and render it with Cycles (CPU)",
                 "trace": "trace a scene in the core only: the detector image and a summary, no Blender",
                 "blend": "trace scenes and save each as a .blend with its Cycles settings and camera, unrendered "
                          "(jobs for a render farm such as Flamenco)"}[name]
        command = commands.add_parser(name, help=blurb, description=blurb + ". Writes " + {
            "render": "render.png, detector.png, scene.blend and summary.json into --out (with --blend-only no "
                      "render.png)",
            "trace": "detector.png and summary.json into --out",
            "blend": "scene.blend, detector.png and summary.json into --out/NAME for each scene NAME"}[name] +
            ". Under torchrun (several processes) the trace is sharded over them and only rank 0 writes.")
        if name == "blend":
            command.add_argument("scenes", nargs="+", metavar="SCENE",
                                 help="scene files (TOML, see SCENES.md) or built-in scenes' names")
        else:
            command.add_argument("scene", nargs="?", default=None,
                                 help="a scene file (TOML, see SCENES.md) or a built-in scene's name (default: the built-in 'default')")
        command.add_argument("--out", default="out", help="output folder (default: out)")
        command.add_argument("--dtype", choices=("float32", "float64"), default=None,
                             help="the trace's float type (default: float32, float64 for a coherent scene)")
        if name != "blend":
            command.add_argument("--image-npy", action="store_true", dest="image_npy",
                                 help="also write detector.npy: the detector image [H, W] in W per pixel, float64")
        command.add_argument("--rays", type=_positive, default=None,
                             help="rays per source (an integer >= 1), overriding the scene file")
        command.add_argument("--device", type=_device, default="cpu",
                             help="where the trace runs: cpu (default), cuda, cuda:N (a CUDA build of torch and a GPU; "
                                  "the trace's masked loop never waits for the device inside a bounce)")
        command.add_argument("--threads", type=_threads, default="auto",
                             help="torch threads for the trace: 'auto' (default: torch's, or one where the cores are "
                                  "busy and one is faster, timed as the trace goes), 'torch' (torch's setting as it is), "
                                  "or an integer >= 1")
        command.add_argument("--memory", type=_bytes, default=2e9,
                             help="working memory of the trace, such as 2GB or 500MB (default 2GB): any number of rays "
                                  "is streamed through the tracer in chunks that fit")
        if name == "render":
            command.add_argument("--blend-only", action="store_true", dest="blend_only",
                                 help="build the scene and save scene.blend with its Cycles settings and camera, "
                                      "but render nothing (a render farm's job)")
        if name in ("render", "blend"):
            command.add_argument("--samples", type=_positive, default=None,
                                 help="Cycles samples per pixel, an integer >= 1 (default: the scene's, else 32)")
            command.add_argument("--resolution", type=_resolution, default=None,
                                 help="render size, both integers >= 1, such as 640x480 (default: the camera's)")
            command.add_argument("--draw-rays", type=_non_negative, default=None, dest="draw_rays",
                                 help="how many emitted rays to draw with their paths, an integer >= 0 "
                                      "(default: the scene's, else 200; 0: none)")
        command.set_defaults(run=_blend if name == "blend" else _trace_or_render)
    scenes = commands.add_parser("scenes", help="list the built-in scenes", description="List the built-in scenes.")
    scenes.set_defaults(run=_scenes)
    bench = commands.add_parser("bench", help="print (and write as Markdown) error against run time for the core's methods",
                                description="Error against run time for the core's methods, each error against an "
                                            "extended-precision reference on the same rays. Needs no Blender.")
    bench.add_argument("--out", default="bench.md", help="Markdown file to write (default: bench.md; '' to skip)")
    bench.add_argument("--quick", action="store_true", help="fewer rays and steps (seconds instead of a minute)")
    bench.add_argument("--no-mesh", action="store_true", help="leave out the mesh rows")
    bench.set_defaults(run=_bench)
    blurb = "design a glass slab whose caustic draws TARGET (an image file or a built-in target)"
    caustic = commands.add_parser("caustic", help=blurb, description=blurb[0].upper() + blurb[1:] + ": an optimal-"
                                  "transport start, then Adam on the exit face through the refracting trace. Writes "
                                  "heights.npy, lens.obj, caustic.png, target.png, caustic.toml and summary.json into "
                                  "--out. Lengths in mm.")
    caustic.add_argument("target", nargs="?", default=None, help="an image file (PNG, JPEG, ...) or a built-in target")
    caustic.add_argument("--targets", action="store_true", help="list the built-in targets")
    caustic.add_argument("--out", default="caustic", help="output folder (default: caustic)")
    caustic.add_argument("--size", type=lambda t: _integer(t, 8), default=256, help="the target's and receiver's pixels per side (default 256)")
    caustic.add_argument("--steps", type=_non_negative, default=24, help="Adam steps (default 24; 0: the transport start only)")
    caustic.add_argument("--rays", type=_positive, default=1_000_000,
                         help="rays per step (default 1,000,000; the check re-traces with 4x as many)")
    caustic.add_argument("--grid", type=lambda t: _integer(t, 4), default=None,
                         help="the face's control heights per side (default: 8 per pixel of --size, at most 2048)")
    caustic.add_argument("--refine", type=lambda t: _integer(t, 4), default=None,
                         help="control heights per side of Adam's correction (default: --size, at most --grid)")
    caustic.add_argument("--lens-size", type=_number, default=50.0, dest="lens_size", help="the slab's square side, mm (default 50)")
    caustic.add_argument("--distance", type=_number, default=300.0, help="exit face to receiver, mm (default 300)")
    caustic.add_argument("--thickness", type=_number, default=5.0, help="the slab's thinnest, mm (default 5)")
    caustic.add_argument("--glass", default="N-BK7", help="a catalogue glass (default N-BK7)")
    caustic.add_argument("--seed", type=_non_negative, default=0, help="random seed (default 0)")
    caustic.add_argument("--init", choices=("transport", "flat"), default="transport",
                         help="the start: the optimal transport map (default) or a flat face (for comparison)")
    caustic.add_argument("--step", type=_number, default=None,
                         help="Adam's step, in receiver pixels of light moved per step (default 0.02 from the transport "
                              "start, 0.1 from a flat face; decayed to a tenth)")
    caustic.set_defaults(run=_caustic)
    from .addon_build import add_subcommand  # `addon build`: the Blender extension zip (no torch needed)
    add_subcommand(commands)
    return top


INTERRUPTED = 130  # 128 + SIGINT, what a shell reports for a command stopped by Ctrl-C


def main(argv=None):
    """Run a command; its exit status: 0 done, 1 an error in the input or the outputs (`error: ...`
    on stderr, found before any work), 2 a bad command line, 130 stopped by Ctrl-C (the earlier
    outputs left as they were; during a render `pipeline.run` ends the process itself)."""
    args = parser().parse_args(argv)
    if args.command is None:
        parser().print_help()
        return 2
    try:
        return args.run(args)
    except KeyboardInterrupt:
        sys.stderr.write("\ninterrupted: stopped; the earlier outputs are as they were\n")
        return INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
