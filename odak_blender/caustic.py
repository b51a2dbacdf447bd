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

OUTPUTS = ("heights.npy", "lens.obj", "caustic.png", "target.png", "convergence.png", "caustic.toml", "scene.blend",
           "summary.json")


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
    """The designed system as a scene file (SCENES.md): the beam, the slab, the receiver; for
    `render`, a camera, a sun, a bench under the system and the [render] settings.

    The camera looks from beyond the receiver, above and to the side (a three-quarter view),
    so that the receiver's image is seen from the side its normal points to (as the design
    reads: row 0 the +y edge, columns along +x) with the slab behind it; its pose scales with
    `distance` (the framing stays the same), the bench and the drawn rays with the lens's
    size. The bench is a grey absorber below the beam and the receiver: no ray of the design
    reaches it (the trace is the same without it); it gives the glass and its shadow
    something to be seen against."""
    w, h = resolution
    side = max(size, receiver)
    bench_y = -1.2 * side  # well below the slab and the receiver (their lower edges at -side / 2)
    return f"""# A caustic slab designed by `python -m odak_blender caustic`: trace it with
#   python -m odak_blender trace caustic.toml --rays N
# or see it in Blender (render.png, scene.blend) with
#   python -m odak_blender render caustic.toml
[scene]
name = "caustic"
fresnel = true  # Fresnel reflection at both faces (the design itself leaves it out)
fresnel_mode = "weight"  # each ray keeps T = 1 - R of its power ("roulette": reflect a ray with probability R)

[[source]]
type = "collimated"
center = [0.0, 0.0, {-(thickness + 1.0):.9g}]
direction = [0.0, 0.0, 1.0]
up = [0.0, 1.0, 0.0]
size = [{size:.9g}, {size:.9g}]
rays = {rays}
wavelength = {wavelength:.9g}
jitter = true  # one ray at a random point of each grid cell (the design's rays were random too)
seed = 0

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

[[element]]  # a bench under the system, for the render: no ray of the beam reaches it
name = "bench"
material = "absorber"
shape = "rectangle"
center = [0.0, {bench_y:.9g}, {0.5 * distance:.9g}]
normal = [0.0, 1.0, 0.0]
up = [0.0, 0.0, 1.0]
size = [{12.0 * side:.9g}, {3.0 * distance:.9g}]
color = [0.4, 0.4, 0.4]

[detector]
center = [0.0, 0.0, {distance:.9g}]
normal = [0.0, 0.0, 1.0]
up = [0.0, 1.0, 0.0]
size = [{receiver:.9g}, {receiver:.9g}]
resolution = [{w}, {h}]

[camera]  # beyond the receiver, above and to the side: its image as designed, the slab behind it
position = [{0.53 * distance:.9g}, {0.47 * distance:.9g}, {2.07 * distance:.9g}]
look_at = [0.0, {-0.1 * side:.9g}, {0.5 * distance:.9g}]
up = [0.0, 1.0, 0.0]
fov = 40.0
resolution = [640, 480]

[[light]]
type = "sun"
position = [0.5, 1.0, 0.3]
power = 2.5

[render]
samples = 32
detector_image = "intensity"  # the caustic in grey, as the target is
draw_rays = 24
ray_radius = {0.002 * side:.9g}
world_up = [0.0, 1.0, 0.0]
"""


def figures(image, target):
    """SSIM and PSNR (scikit-image's) of the caustic against the target (luminance in [0, 1]),
    the caustic normalised to the target's power: a lens moves light, it cannot make any, so
    the two pictures are compared at equal total power (no clipping)."""
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    image = np.asarray(image, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    total = image.sum()
    a = image * (target.sum() / total) if total > 0 else image
    return {"ssim": float(structural_similarity(a, target, data_range=1.0)),
            "psnr_db": float(peak_signal_noise_ratio(target, a, data_range=1.0))}


def retrace(toml, rays, seed=1, fresnel_mode=None):
    """The bar's independent check: `toml` (the written caustic.toml) loaded and traced by the
    general tracer with `rays` rays, one at a random point of each cell of the source's grid
    (drawn from `seed`: positions the design never used), Fresnel reflection at both faces
    on (as the file says: transmission weights; or `fresnel_mode`); returns the `Result`."""
    from core.scene import trace
    from core.scene_file import load_scene

    scene = load_scene(toml)  # fresnel = true and jitter = true in the file
    scene.seed = seed
    if fresnel_mode is not None:
        scene.fresnel_mode = fresnel_mode
    for source in scene.sources:
        source.set_count(rays)
        source.seed = seed  # random positions of the check's own
    return trace(scene, dtype=torch.float64)


def convergence_png(path, losses, ssims, checked=None, start=None):
    """Loss (log scale) and SSIM against step (matplotlib, Agg), written atomically; `checked`:
    the independent re-trace's SSIM, drawn as a point after the last step; `start`: the SSIM
    of the transport start (step 0)."""
    import io

    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    figure = Figure(figsize=(6.4, 3.6), dpi=100)
    left = figure.add_subplot(1, 1, 1)
    steps = np.arange(1, len(losses) + 1)
    left.semilogy(steps, losses, color="tab:blue", linewidth=1.2)
    left.set_xlabel("Adam step")
    left.set_ylabel("loss", color="tab:blue")
    right = left.twinx()
    if start is not None:
        right.plot(np.arange(0, len(ssims) + 1), [start, *ssims], color="tab:orange", linewidth=1.2,
                   label="SSIM of the step's trace (0: the transport start)")
    else:
        right.plot(steps, ssims, color="tab:orange", linewidth=1.2, label="SSIM of the step's trace")
    if checked is not None:
        right.plot([len(losses)], [checked], "o", color="tab:red", label=f"independent re-trace: {checked:.3f}")
    right.set_ylabel("SSIM", color="tab:orange")
    right.set_ylim(0.0, 1.0)
    right.legend(loc="lower right", fontsize=8)
    left.set_title("caustic design: convergence", fontsize=10)
    figure.tight_layout()
    data = io.BytesIO()
    figure.savefig(data, format="png")
    write_atomic(path, data.getvalue())


def run(target, out="caustic", size=256, steps=24, rays=1_000_000, grid=None, lens_size=50.0, distance=300.0,
        glass="N-BK7", thickness=5.0, seed=0, init="transport", quiet=False, exit_on_interrupt=False, blend=True,
        step_pixels=None, refine=None):
    """Design, then write the outputs (module notes); returns the summary dict."""
    from core import caustic

    picture = load_target(target, size)  # a bad target fails here, before any output
    grid = caustic.default_grid(picture.shape) if grid is None else grid
    names = OUTPUTS if blend else tuple(name for name in OUTPUTS if name != "scene.blend")
    outputs = OutputSet(out, names)
    try:
        outputs.open()
        with Interrupts(outputs, exit_now=exit_on_interrupt) as interrupts:
            clock = time.perf_counter()
            designer = caustic.Designer(picture, size=lens_size, distance=distance, grid=grid, glass=glass,
                                        thickness=thickness, rays=rays, seed=seed, init=init, steps=steps,
                                        step_pixels=step_pixels, refine=refine)
            ssims = []
            start = None if designer.initial_image is None else figures(designer.initial_image.cpu().numpy(),
                                                                        picture)["ssim"]
            started = time.perf_counter()
            for step in range(steps):
                interrupts.check()
                loss = designer.step()
                ssims.append(figures(designer.image.cpu().numpy(), picture)["ssim"])
                if not quiet:
                    left = (time.perf_counter() - started) / (step + 1) * (steps - step - 1)
                    print(f"\r  step {step + 1}/{steps}  loss {loss:.4g}  SSIM {ssims[-1]:.3f}  {left:.0f} s left ",
                          end="", flush=True)
            if not quiet and steps:
                print()
            interrupts.check()
            result = designer.finish()
            design_seconds = time.perf_counter() - clock
            image = result.image.detach().double().cpu().numpy()
            heights = result.heights.detach().double().cpu().numpy()
            np.save(outputs.path("heights.npy"), heights)
            write_atomic(outputs.path("lens.obj"), obj_text(result.surface.tessellate()).encode())
            save_image(outputs.path("target.png"), torch.from_numpy(picture), cmin=0.0, cmax=1.0)
            write_atomic(outputs.path("caustic.toml"), scene_text(lens_size, distance, thickness, glass, lens_size,
                                                                 (size, size), rays, result.wavelength).encode())
            check_clock = time.perf_counter()
            checked = retrace(outputs.path("caustic.toml"), 4 * rays, seed=seed + 1)
            check_seconds = time.perf_counter() - check_clock
            caustic_image = checked.image.detach().double().cpu().numpy()
            save_image(outputs.path("caustic.png"),
                       torch.from_numpy(caustic_image / max(caustic_image.max(), 1e-300)), cmin=0.0, cmax=1.0)
            check = figures(caustic_image, picture)
            roulette = retrace(outputs.path("caustic.toml"), 4 * rays, seed=seed + 1, fresnel_mode="roulette")
            check_roulette = figures(roulette.image.detach().double().cpu().numpy(), picture)
            convergence_png(outputs.path("convergence.png"), result.losses, ssims, check["ssim"], start)
            if blend:
                from .caustic_render import write_blend
                write_blend(outputs.path("caustic.toml"), checked, outputs.path("scene.blend"))
            slope_x, slope_y = np.gradient(heights, lens_size / (grid - 1))
            summary = {"target": str(target), "size_px": size, "steps": steps, "rays_per_step": rays, "grid": grid,
                       "refine": designer.refine,
                       "init": init, "step_pixels": designer.lr / designer.pixel_lr,
                       "lens_size_mm": lens_size, "distance_mm": distance, "glass": glass,
                       "seconds": time.perf_counter() - clock, "design_seconds": design_seconds,
                       **check,
                       "check": {"what": "caustic.toml re-traced by the general tracer: 4x the rays at fresh random "
                                         "positions (one in each cell of the source's grid), Fresnel on: each "
                                         "ray keeps T = 1 - R of its power; 'roulette': the same with Fresnel "
                                         "by Russian roulette (unbiased, noisier)",
                                 "rays": 4 * rays, "fresnel": "weight", "seconds": check_seconds,
                                 "detected_power": float(caustic_image.sum()),
                                 "roulette": {**check_roulette, "fresnel": "roulette",
                                              "detected_power": float(roulette.image.sum())}},
                       "design_trace": {**figures(image, picture), "rays": rays, "fresnel": False},
                       "thickness_mm": {"min": thickness, "max": thickness + float(heights.max() - heights.min())},
                       "steepest_slope_deg": math.degrees(math.atan(float(np.hypot(slope_x, slope_y).max()))),
                       "loss": {"first": result.losses[0] if result.losses else None,
                                "last": result.losses[-1] if result.losses else None},
                       "ssim_start": start, "ssim_per_step": ssims,
                       "detected_power": float(image.sum()), "stats": result.stats,
                       "outputs": {name: outputs.final(name) for name in names}}
            write_atomic(outputs.path("summary.json"), json.dumps(summary, indent=2).encode())
            with _sigint_noted():
                outputs.commit(set(names))
                outputs.close(ok=True)
    except BaseException:
        outputs.close(ok=False)
        raise
    if not quiet:
        print(f"SSIM {summary['ssim']:.3f}, PSNR {summary['psnr_db']:.1f} dB (caustic.toml re-traced, {4 * rays} rays, "
              f"Fresnel on), {summary['seconds']:.1f} s; thickness {summary['thickness_mm']['min']:.3g} to "
              f"{summary['thickness_mm']['max']:.3g} mm, steepest slope {summary['steepest_slope_deg']:.2f} deg")
        for name in names:
            print(f"  {name:<15} {summary['outputs'][name]}")
    return summary
