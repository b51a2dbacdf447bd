"""`python -m odak_blender caustic TARGET`: design a glass slab whose light draws TARGET.

The design is `core.caustic.design` (an optimal-transport start, then Adam on the height
field through the refracting trace). The outputs are one set (`pipeline.OutputSet`: written
into a temporary folder inside --out and moved in at the end; a bad target or folder is
refused before any work and writes nothing):

    heights.npy   the exit face's control heights (mm, row 0 the -y edge, as SCENES.md reads them)
    lens.obj      the slab as a closed triangle mesh (mm), for a machine shop or a 3D printer
    caustic.png   the caustic on the receiver: an independent trace with fresh rays
    target.png    the target as used (luminance, the size of the receiver's image)
    caustic.toml  the designed system as a scene file: `trace caustic.toml` reproduces the
                  caustic through the general tracer
    summary.json  the figures: SSIM and PSNR (scikit-image) of the caustic against the
                  target, steps, seconds, rays per step, the slab's thickness range and its
                  steepest slope
"""
import json
import math
import time

import numpy as np
import torch

from core.tools import save_image, write_atomic

from .caustic_targets import load_target
from .pipeline import Interrupts, OutputSet, _sigint_noted

OUTPUTS = ("heights.npy", "lens.obj", "caustic.png", "target.png", "caustic.toml", "summary.json")


def obj_text(tessellation):
    """A Wavefront OBJ of a `Tessellation`: positions welded (a closed solid is one watertight
    mesh, as a 3D printer needs it), each corner keeping its own normal where they are given
    (`f v//vn`: creases stay sharp)."""
    v = tessellation.vertices.detach().double().cpu().numpy()
    key = np.round(v, 9)  # nm in mm: coincident vertices of the pieces (top, walls, back) become one
    unique, welded = np.unique(key, axis=0, return_inverse=True)
    welded = welded.reshape(-1)
    f = tessellation.faces.cpu().numpy()
    lines = ["# odak-blender caustic slab, millimetres"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in unique]
    if tessellation.normals is not None:
        n = tessellation.normals.detach().double().cpu().numpy()
        lines += [f"vn {x:.9g} {y:.9g} {z:.9g}" for x, y, z in n]
        lines += ["f " + " ".join(f"{welded[i] + 1}//{i + 1}" for i in face) for face in f]
    else:
        lines += ["f " + " ".join(str(welded[i] + 1) for i in face) for face in f]
    return "\n".join(lines) + "\n"


def scene_text(size, distance, thickness, glass, receiver, resolution, rays, wavelength):
    """The designed system as a scene file (SCENES.md): the beam, the slab, the receiver."""
    w, h = resolution
    return f"""# A caustic slab designed by `python -m odak_blender caustic`: trace it with
#   python -m odak_blender trace caustic.toml --rays N
[scene]
name = "caustic"

[[source]]
type = "collimated"
center = [0.0, 0.0, {-(thickness + 1.0):.9g}]
direction = [0.0, 0.0, 1.0]
up = [0.0, 1.0, 0.0]
size = [{size:.9g}, {size:.9g}]
rays = {rays}
wavelength = {wavelength:.9g}

[[element]]
name = "caustic lens"
material = "glass"
glass = "{glass}"
shape = "heightfield"
center = [0.0, 0.0, 0.0]
normal = [0.0, 0.0, 1.0]
up = [0.0, 1.0, 0.0]
size = [{size:.9g}, {size:.9g}]
heights = "heights.npy"
thickness = {thickness:.9g}

[detector]
center = [0.0, 0.0, {distance:.9g}]
normal = [0.0, 0.0, 1.0]
up = [0.0, 1.0, 0.0]
size = [{receiver:.9g}, {receiver:.9g}]
resolution = [{w}, {h}]
"""


def figures(image, target):
    """SSIM and PSNR (scikit-image's) of the caustic against the target, both scaled to peak 1."""
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    a = image / image.max() if image.max() > 0 else image
    b = target / target.max()
    return {"ssim": float(structural_similarity(a, b, data_range=1.0)),
            "psnr_db": float(peak_signal_noise_ratio(b, a, data_range=1.0))}


def run(target, out="caustic", size=256, steps=200, rays=200_000, grid=64, lens_size=50.0, distance=300.0,
        glass="N-BK7", thickness=5.0, seed=0, quiet=False, exit_on_interrupt=False):
    """Design, then write the outputs (module notes); returns the summary dict."""
    from core import caustic

    picture = load_target(target, size)  # a bad target fails here, before any output
    outputs = OutputSet(out, OUTPUTS)
    try:
        outputs.open()
        with Interrupts(outputs, exit_now=exit_on_interrupt) as interrupts:
            clock = time.perf_counter()

            def progress(step, total, loss):
                if not quiet:
                    spent = time.perf_counter() - clock
                    left = spent / step * (total - step)
                    print(f"\r  step {step}/{total}  loss {loss:.4g}  {left:.0f} s left", end="", flush=True)

            result = caustic.design(picture, size=lens_size, distance=distance, grid=grid, glass=glass,
                                    thickness=thickness, rays=rays, steps=steps, seed=seed, progress=progress)
            if not quiet and steps:
                print()
            interrupts.check()
            image = result.image.detach().double().cpu().numpy()
            heights = result.heights.detach().double().cpu().numpy()
            np.save(outputs.path("heights.npy"), heights)
            write_atomic(outputs.path("lens.obj"), obj_text(result.surface.tessellate()).encode())
            save_image(outputs.path("caustic.png"), torch.from_numpy(image / max(image.max(), 1e-300)), cmin=0.0, cmax=1.0)
            save_image(outputs.path("target.png"), torch.from_numpy(picture), cmin=0.0, cmax=1.0)
            write_atomic(outputs.path("caustic.toml"), scene_text(lens_size, distance, thickness, glass, lens_size,
                                                                 (size, size), rays, result.wavelength).encode())
            slope_x, slope_y = np.gradient(heights, lens_size / (grid - 1))
            summary = {"target": str(target), "size_px": size, "steps": steps, "rays_per_step": rays, "grid": grid,
                       "lens_size_mm": lens_size, "distance_mm": distance, "glass": glass,
                       "seconds": result.seconds, **figures(image, picture),
                       "thickness_mm": {"min": thickness, "max": thickness + float(heights.max() - heights.min())},
                       "steepest_slope_deg": math.degrees(math.atan(float(np.hypot(slope_x, slope_y).max()))),
                       "loss": {"first": result.losses[0] if result.losses else None,
                                "last": result.losses[-1] if result.losses else None},
                       "detected_power": float(image.sum()), "stats": result.stats,
                       "outputs": {name: outputs.final(name) for name in OUTPUTS}}
            write_atomic(outputs.path("summary.json"), json.dumps(summary, indent=2).encode())
            with _sigint_noted():
                outputs.commit(set(OUTPUTS))
                outputs.close(ok=True)
    except BaseException:
        outputs.close(ok=False)
        raise
    if not quiet:
        print(f"SSIM {summary['ssim']:.3f}, PSNR {summary['psnr_db']:.1f} dB, {summary['seconds']:.1f} s; "
              f"thickness {summary['thickness_mm']['min']:.3g} to {summary['thickness_mm']['max']:.3g} mm, "
              f"steepest slope {summary['steepest_slope_deg']:.2f} deg")
        for name in OUTPUTS:
            print(f"  {name:<13} {summary['outputs'][name]}")
    return summary
