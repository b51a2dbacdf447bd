"""Command line: `python -m odak_blender COMMAND`.

  bench   error against run time of the core's methods (no Blender needed)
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


def parser():
    top = argparse.ArgumentParser(prog="python -m odak_blender", description="odak-blender: differentiable raytracing in PyTorch with Blender as its eye")
    commands = top.add_subparsers(dest="command", metavar="COMMAND")
    bench = commands.add_parser("bench", help="print (and write as Markdown) error against run time for the core's methods",
                                description="Error against run time for the core's methods, each error against an "
                                            "extended-precision reference on the same rays. Needs no Blender.")
    bench.add_argument("--out", default="bench.md", help="Markdown file to write (default: bench.md; '' to skip)")
    bench.add_argument("--quick", action="store_true", help="fewer rays and steps (seconds instead of a minute)")
    bench.add_argument("--no-mesh", action="store_true", help="leave out the mesh rows")
    bench.set_defaults(run=_bench)
    return top


def main(argv=None):
    args = parser().parse_args(argv)
    if args.command is None:
        parser().print_help()
        return 2
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
