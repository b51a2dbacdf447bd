"""Cycles' own caustics (MNEE) against the core's, on a caustic design.

    python benchmarks/cycles_caustics.py DESIGN [--samples 64] [--ray-factor 4] [--detail N]
                                         [--scale 0.01] [--seed 0] [--threads N] [--save DIR] [--json FILE]

DESIGN is a folder written by `python -m odak_blender caustic` (caustic.toml, heights.npy,
target.png). Two pictures of the same receiver at the detector's resolution:

- core: caustic.toml traced by the general tracer (`core.scene.trace`, float64) with
  `--ray-factor` times the rays the file gives (Fresnel as the file says);
- cycles: `odak_blender.caustic_render.cycles_caustic`, Cycles' manifold next-event
  estimation through the exit face with `--samples` samples per pixel, no denoiser
  (see that module for the scene and for MNEE's limits).

Printed: the seconds of each (the core's trace; Cycles' render alone, and its build), and
SSIM and PSNR (scikit-image) of cycles against core, cycles against the target and core
against the target. Each comparison puts the reference (the second picture) at peak 1 and
the other at the reference's total power (a lens moves light, it makes none), data range 1;
the target is target.png's luminance (0..1) as the design used it. Also: the share of the
receiver's pixels each picture lights (above 1 % of its peak) and the power centroids (x, y
in the detector's frame, scene units), which tell a picture that is mirrored or shifted.
`--save DIR` writes the three pictures side by side (cycles | core | target, each at its own
peak) as compare.png, and cycles.npy / core.npy.
"""
import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402


def compare(image, reference):
    """SSIM and PSNR of `image` against `reference`: the reference at peak 1, the image at its total."""
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    b = np.asarray(reference, dtype=np.float64)
    b = b / b.max()
    a = np.asarray(image, dtype=np.float64)
    a = a * (b.sum() / a.sum()) if a.sum() > 0 else a
    return {"ssim": float(structural_similarity(a, b, data_range=1.0)),
            "psnr_db": float(peak_signal_noise_ratio(b, a, data_range=1.0))}


def centroid(image, size):
    """The power centroid (x along right, y along up, scene units) of a detector-oriented image."""
    image = np.asarray(image, dtype=np.float64)
    H, W = image.shape
    w, h = size
    x = (np.arange(W) + 0.5 - W / 2) * (w / W)
    y = (H / 2 - np.arange(H) - 0.5) * (h / H)
    total = image.sum()
    return [float((image.sum(0) * x).sum() / total), float((image.sum(1) * y).sum() / total)]


def lit(image):
    image = np.asarray(image, dtype=np.float64)
    return float((image > 0.01 * image.max()).mean())


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("design", help="a folder written by `python -m odak_blender caustic`")
    parser.add_argument("--samples", type=int, default=64, help="Cycles samples per pixel (default 64)")
    parser.add_argument("--ray-factor", type=float, default=4.0,
                        help="the core's rays: this times the file's (default 4)")
    parser.add_argument("--detail", type=int, default=None,
                        help="the exit face's grid intervals in Blender (default: 4 per pixel)")
    parser.add_argument("--scale", type=float, default=None,
                        help="Blender units per scene unit (default caustic_render.CYCLES_SCALE)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="Cycles' and torch's threads (default: all cores)")
    parser.add_argument("--save", default=None, help="a folder for compare.png, cycles.npy, core.npy")
    parser.add_argument("--json", default=None, help="write the figures here")
    args = parser.parse_args(argv)

    from PIL import Image

    from core.scene import trace
    from core.scene_file import load_scene
    from odak_blender import caustic_render

    toml = os.path.join(args.design, "caustic.toml")
    target = np.asarray(Image.open(os.path.join(args.design, "target.png")).convert("L"), dtype=np.float64) / 255.0
    if args.threads:
        torch.set_num_threads(args.threads)

    scene = load_scene(toml)
    rays = sum(s.emitted() for s in scene.sources)
    for source in scene.sources:
        source.set_count(int(round(args.ray_factor * source.emitted())))
    clock = time.perf_counter()
    with torch.no_grad():
        traced = trace(scene, dtype=torch.float64, threads=args.threads or "auto")
    core_seconds = time.perf_counter() - clock
    core = traced.image.numpy()

    scale = caustic_render.CYCLES_SCALE if args.scale is None else args.scale
    clock = time.perf_counter()
    cycles, render_seconds = caustic_render.cycles_caustic(toml, samples=args.samples, seed=args.seed,
                                                           detail=args.detail, scale=scale, scene=load_scene(toml),
                                                           threads=args.threads)
    cycles_seconds = time.perf_counter() - clock
    size = [float(v) for v in scene.detector.size]
    figures = {
        "design": os.path.abspath(args.design), "resolution": list(core.shape[::-1]),
        "core": {"rays": int(sum(s.emitted() for s in scene.sources)), "file_rays": int(rays), "seconds": core_seconds,
                 "lit": lit(core), "centroid": centroid(core, size)},
        "cycles": {"samples": args.samples, "scale": scale, "render_seconds": render_seconds,
                   "build_and_render_seconds": cycles_seconds, "lit": lit(cycles), "centroid": centroid(cycles, size)},
        "target": {"lit": lit(target), "centroid": centroid(target, size)},
        "cycles_vs_core": compare(cycles, core), "cycles_vs_target": compare(cycles, target),
        "core_vs_target": compare(core, target),
    }
    print(f"design {figures['design']}  ({core.shape[1]}x{core.shape[0]} px)")
    print(f"core    {figures['core']['rays']:>10,} rays        {core_seconds:8.2f} s   lit {figures['core']['lit']:.3f}  "
          f"centroid ({figures['core']['centroid'][0]:+.3f}, {figures['core']['centroid'][1]:+.3f})")
    print(f"cycles  {args.samples:>10} samples/px  {render_seconds:8.2f} s (render; {cycles_seconds:.2f} s with the build)   "
          f"lit {figures['cycles']['lit']:.3f}  centroid ({figures['cycles']['centroid'][0]:+.3f}, "
          f"{figures['cycles']['centroid'][1]:+.3f})")
    print(f"target  {'':>22}            lit {figures['target']['lit']:.3f}  centroid "
          f"({figures['target']['centroid'][0]:+.3f}, {figures['target']['centroid'][1]:+.3f})")
    for key in ("cycles_vs_core", "cycles_vs_target", "core_vs_target"):
        print(f"{key:<17} SSIM {figures[key]['ssim']:.3f}  PSNR {figures[key]['psnr_db']:6.2f} dB")
    if args.save:
        os.makedirs(args.save, exist_ok=True)
        np.save(os.path.join(args.save, "cycles.npy"), cycles)
        np.save(os.path.join(args.save, "core.npy"), core)
        row = np.concatenate([p / p.max() for p in (cycles, core, target)], axis=1)
        picture = Image.fromarray((np.clip(row, 0.0, 1.0) * 255).round().astype(np.uint8))
        picture.resize((row.shape[1] * 4, row.shape[0] * 4), Image.NEAREST).save(os.path.join(args.save, "compare.png"))
    if args.json:
        with open(args.json, "w") as stream:
            json.dump(figures, stream, indent=2)
    return figures


if __name__ == "__main__":
    main()
