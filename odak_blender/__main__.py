"""Command line: `python -m odak_blender COMMAND`.

  render  trace a scene in the core, build it in Blender and render it with Cycles
  trace   the same without Blender: detector image and summary
  scenes  list the built-in scenes
  bench   error against run time of the core's methods (no Blender needed)
  addon   `addon build`: the Blender extension zip (see addon/README.md)
"""
import argparse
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


def _resolution(text):
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 640x480, got {text!r}") from None
    if width < 1 or height < 1:
        raise argparse.ArgumentTypeError(f"expected positive sizes, got {text!r}")
    return width, height


def _positive(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _non_negative(text):
    value = _positive(text) if text != "0" else 0
    return value


def _trace_or_render(args):
    from core.scene_file import SceneFileError
    from . import pipeline

    try:
        pipeline.run(args.scene, out=args.out, samples=getattr(args, "samples", None),
                     resolution=getattr(args, "resolution", None), draw_rays=getattr(args, "draw_rays", None),
                     render=args.command == "render", rays=args.rays)
    except (SceneFileError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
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


def parser():
    top = argparse.ArgumentParser(prog="python -m odak_blender", description="odak-blender: differentiable raytracing in PyTorch with Blender as its eye")
    commands = top.add_subparsers(dest="command", metavar="COMMAND")
    for name in ("render", "trace"):
        blurb = ("trace a scene in the core, build it in Blender and render it with Cycles (CPU)" if name == "render" else
                 "trace a scene in the core only: the detector image and a summary, no Blender")
        command = commands.add_parser(name, help=blurb, description=blurb + ". Writes " +
                                      ("render.png, detector.png, scene.blend and summary.json" if name == "render" else
                                       "detector.png and summary.json") + " into --out.")
        command.add_argument("scene", nargs="?", default=None,
                             help="a scene file (TOML, see SCENES.md) or a built-in scene's name (default: the built-in 'default')")
        command.add_argument("--out", default="out", help="output folder (default: out)")
        command.add_argument("--rays", type=_positive, default=None, help="rays per source, overriding the scene file")
        if name == "render":
            command.add_argument("--samples", type=_positive, default=None, help="Cycles samples per pixel (default: the scene's, else 32)")
            command.add_argument("--resolution", type=_resolution, default=None, help="render size WIDTHxHEIGHT (default: the camera's)")
            command.add_argument("--draw-rays", type=_non_negative, default=None, dest="draw_rays",
                                 help="how many emitted rays to draw with their paths (default: the scene's, else 200; 0: none)")
        command.set_defaults(run=_trace_or_render)
    scenes = commands.add_parser("scenes", help="list the built-in scenes", description="List the built-in scenes.")
    scenes.set_defaults(run=_scenes)
    bench = commands.add_parser("bench", help="print (and write as Markdown) error against run time for the core's methods",
                                description="Error against run time for the core's methods, each error against an "
                                            "extended-precision reference on the same rays. Needs no Blender.")
    bench.add_argument("--out", default="bench.md", help="Markdown file to write (default: bench.md; '' to skip)")
    bench.add_argument("--quick", action="store_true", help="fewer rays and steps (seconds instead of a minute)")
    bench.add_argument("--no-mesh", action="store_true", help="leave out the mesh rows")
    bench.set_defaults(run=_bench)
    from .addon_build import add_subcommand  # `addon build`: the Blender extension zip (no torch needed)
    add_subcommand(commands)
    return top


def main(argv=None):
    args = parser().parse_args(argv)
    if args.command is None:
        parser().print_help()
        return 2
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
