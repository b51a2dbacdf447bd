"""The main job: load a scene, trace it in the core, build it in Blender, render, write.

`run()` is what `python -m odak_blender render|trace` calls; it is also usable from
Python and from Blender's own Python. Every output is written to a temporary file and
renamed, so an interrupted run never leaves a half-written file over a good one.
"""
import json
import math
import os
import sys
import threading
import time
from importlib import resources

import torch

from core.elements import D_LINE, Lens, paraxial
from core.scene import trace
from core.scene_file import load_scene
from core.tools import save_image, write_atomic


def builtin_scenes():
    """{name: path} of the scenes shipped in odak_blender/scenes: 'default' first, then by name."""
    folder = resources.files("odak_blender") / "scenes"
    found = sorted((p for p in folder.iterdir() if p.name.endswith(".toml")), key=lambda p: (p.name != "default.toml", p.name))
    return {p.name[:-5]: str(p) for p in found}


def resolve_scene(name_or_path):
    if name_or_path is None:
        return builtin_scenes()["default"]
    scenes = builtin_scenes()
    if name_or_path in scenes and not os.path.exists(name_or_path):
        return scenes[name_or_path]
    return name_or_path


def lens_properties(scene):
    """`{name: {efl, bfl, ffl, f_number}}` of each lens element (`core.elements.paraxial`, at the
    d line, 587.56 nm, in air), in scene units; {} for a scene without lenses. A figure that is
    not finite (a lens of zero power has no focus) is None."""
    out = {}
    for element in scene.elements:
        if isinstance(element, Lens):
            with torch.no_grad():
                first = paraxial(element, D_LINE)
            values = {key: float(first[key]) for key in ("efl", "bfl", "ffl", "f_number")}
            out[element.name] = {key: (v if math.isfinite(v) else None) for key, v in values.items()}
    return out


def _lens_figure(lenses):
    def text(value, digits=6):
        return "none" if value is None else f"{value:.{digits}g}"

    return "; ".join(f"{name}: EFL {text(p['efl'])}, BFL {text(p['bfl'])}, FFL {text(p['ffl'])}, "
                     f"f/{text(p['f_number'], 4)}" for name, p in lenses.items()) + " (paraxial, 587.56 nm)"


def spot(image, detector):
    """`{power, centroid [x, y], rms_radius}` of a detector image `[H, W]`: its total power, the
    power-weighted centre of its pixels in the detector's frame (x along `right`, y along `up`,
    scene units, 0 at the centre) and the RMS distance of the power from that centre (None for an
    empty image). Pixel-binned: exact to within a pixel's size / sqrt(6) per axis."""
    image = image.detach().double().cpu()
    height, width = image.shape
    w, h = (float(v) for v in detector.size)
    x = (torch.arange(width, dtype=torch.float64) + 0.5 - width / 2) * (w / width)
    y = (height / 2 - torch.arange(height, dtype=torch.float64) - 0.5) * (h / height)
    power = float(image.sum())
    if not power > 0:
        return {"power": power, "centroid": None, "rms_radius": None}
    cx, cy = float((image.sum(0) * x).sum()) / power, float((image.sum(1) * y).sum()) / power
    r2 = float((image * ((x[None, :] - cx) ** 2 + (y[:, None] - cy) ** 2)).sum()) / power
    return {"power": power, "centroid": [cx, cy], "rms_radius": r2 ** 0.5}


def spots(scene, result):
    """`{wavelength: spot}` on the detector: one entry per wavelength of the trace (its
    per-wavelength images, `result.spectral`), or one for the whole image where the rays
    carry one wavelength or none; {} without a detector. `run` reports them for scenes with
    a lens element (what focuses a spot)."""
    if scene.detector is None or result.image is None:
        return {}
    if result.spectral is None:
        wavelengths = {float(s.wavelength) for s in scene.sources}
        key = f"{wavelengths.pop():g}" if len(wavelengths) == 1 else "all"
        return {key: spot(result.image, scene.detector)}
    return {f"{w:g}": spot(image, scene.detector) for w, image in result.spectral.items()}


def _spot_figure(found):
    parts = [f"{w} nm {s['rms_radius']:.4g}" if s["rms_radius"] is not None else f"{w} nm (nothing detected)"
             for w, s in found.items()]
    return "RMS radius " + ", ".join(parts) + " (scene units, about each spot's centroid)"


class Stage:
    """Times a stage; when it runs longer than a second, shows a ticking line on stderr."""

    def __init__(self, name, log, quiet=False):
        self.name, self.log, self.quiet = name, log, quiet
        self.seconds, self.figure = 0.0, ""

    def __enter__(self):
        self.start = time.perf_counter()
        self._stop = threading.Event()
        if not self.quiet and sys.stderr.isatty():
            self._thread = threading.Thread(target=self._tick, daemon=True)
            self._thread.start()
        elif not self.quiet:
            self._thread = threading.Thread(target=self._note, daemon=True)
            self._thread.start()
        return self

    def _tick(self):
        while not self._stop.wait(1.0):
            sys.stderr.write(f"\r  {self.name} ... {time.perf_counter() - self.start:.0f} s")
            sys.stderr.flush()

    def _note(self):
        if not self._stop.wait(1.0):
            sys.stderr.write(f"  {self.name} ... (running)\n")
            sys.stderr.flush()

    def __exit__(self, kind, value, traceback):
        self._stop.set()
        self.seconds = time.perf_counter() - self.start
        if not self.quiet and sys.stderr.isatty() and self.seconds >= 1.0:
            sys.stderr.write("\r" + " " * 60 + "\r")
        if kind is None:
            self.log.append({"stage": self.name, "seconds": self.seconds, "figure": self.figure})
            if not self.quiet:
                print(f"{self.name:<10} {self.seconds:8.3f} s   {self.figure}", flush=True)
        return False


def run(scene=None, out="out", samples=None, resolution=None, draw_rays=None, render=True, rays=None,
        quiet=False, dtype=torch.float32):
    """Trace (and render) a scene file or a built-in scene name; returns the summary dict.

    Writes into `out`: `detector.png` (if the scene has a detector), and when rendering
    `render.png` and `scene.blend`; always `summary.json`. The summary holds the trace's
    `stats`, `lenses` (the first-order properties of each lens element, `lens_properties`),
    `spots` (per wavelength: the detected power, centroid and RMS radius of the spot on the
    detector, `spots`), the stages with their times and figures, and the outputs.
    """
    log = []
    path = resolve_scene(scene)
    with Stage("load", log, quiet) as stage:
        scene_obj = load_scene(path)
        if rays is not None:
            for source in scene_obj.sources:
                source.count = int(rays)
        stage.figure = f"{len(scene_obj.sources)} source(s), {len(scene_obj.elements)} element(s) from {path}"
    if any(isinstance(e, Lens) for e in scene_obj.elements):
        with Stage("lenses", log, quiet) as stage:
            lenses = lens_properties(scene_obj)
            stage.figure = _lens_figure(lenses)
    else:
        lenses = {}
    settings = dict(scene_obj.render)
    samples = samples or settings.get("samples", 32)
    keep = settings.get("draw_rays", 200) if draw_rays is None else draw_rays
    if render and scene_obj.camera is None:
        raise ValueError(f"{path}: [camera]: missing; a scene needs a camera to render (or use `trace`)")
    os.makedirs(out, exist_ok=True)
    with Stage("trace", log, quiet) as stage:
        with torch.no_grad():
            result = trace(scene_obj, keep_paths=keep if render else 0, dtype=dtype)
        s = result.stats
        stage.figure = (f"{s['rays']:,} rays; max |hit - surface| {s['max_surface_residual']:.2e}; "
                        f"power emitted {s['emitted_power']:.6g} = detected {s['detected_power']:.6g} + absorbed "
                        f"{s['absorbed_power']:.6g} + escaped {s['escaped_power']:.6g} + lost {s['lost_power']:.6g} "
                        f"(balance error {s['power_balance_error']:.1e})")
    outputs = {}
    if result.image is not None:
        with Stage("detector", log, quiet) as stage:
            image = result.image
            peak = float(image.max())
            outputs["detector"] = os.path.join(out, "detector.png")
            save_image(outputs["detector"], image / peak if peak > 0 else image, cmin=0.0, cmax=1.0)
            stage.figure = f"{image.shape[1]}x{image.shape[0]} px, total {float(image.sum()):.6g} W, peak {peak:.3g} W/px"
    found = {}
    if result.image is not None and lenses:
        with Stage("spots", log, quiet) as stage:
            found = spots(scene_obj, result)
            stage.figure = _spot_figure(found)
    if render:
        from . import build
        from . import blender

        with Stage("build", log, quiet) as stage:
            counts = build.build_scene(scene_obj, result, resolution=resolution)
            stage.figure = ", ".join(f"{v} {k}" for k, v in counts.items())
        with Stage("render", log, quiet) as stage:
            outputs["render"] = os.path.join(out, "render.png")
            blender.render(outputs["render"], samples=samples, seed=settings.get("seed", 0))
            stage.figure = f"Cycles, {samples} samples, {build.render_size()} px"
        with Stage("save", log, quiet) as stage:
            outputs["blend"] = os.path.join(out, "scene.blend")
            blender.save_blend(outputs["blend"])
            stage.figure = outputs["blend"]
    summary = {"scene": scene_obj.name, "file": path, "stats": result.stats, "lenses": lenses,
               "spots": found, "stages": log, "outputs": outputs}
    outputs["summary"] = os.path.join(out, "summary.json")
    write_atomic(outputs["summary"], json.dumps(summary, indent=2).encode())
    if not quiet:
        for key, value in outputs.items():
            print(f"  {key:<9} {value}")
    return summary
