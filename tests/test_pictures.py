"""Pictures people can read: drawn rays that cover each source's sampling, a detector image
coloured by wavelength with its scale, a world that glass and mirrors show against, a
collimated beam whose width runs horizontally, and a clean (denoised, clamped) render.

Each check is against a truth computed here from the geometry (the emitted rays' own
positions and directions, the core's sphere intersections for silhouettes), not from the
code under test."""
import json
import math

import numpy as np
import pytest
import torch

from core.scene import Scene, trace
from core.scene_file import SceneFileError, load_scene
from core.sources import CollimatedSource, ConeSource, PointSource
from reference import erode

F64 = torch.float64


def covering_radius(points, drawn):
    """The largest distance from any of `points` to its nearest point of `drawn`."""
    return float(torch.cdist(points, drawn).min(1).values.max())


def grid_ids(values):
    """Column (or row) number of each value along one axis of a grid: the rank among the distinct values."""
    distinct = np.unique(np.round(values, 9))
    return np.searchsorted(distinct, np.round(values, 9)), len(distinct)


# ------------------------------------------------------------------ drawn rays
def test_a_collimated_grid_is_drawn_over_its_whole_cross_section():
    """The issue's case: a 100 x 100 grid, 200 drawn rays. Every k-th ray landed on two
    columns (two flat ribbons); the drawn rays now reach every column and every row, and
    no point of the beam is farther from a drawn ray than about a drawn ray's share of it."""
    source = CollimatedSource([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], size=(1.0, 1.0), rays=10_000)
    origins = source.emit(F64).origin
    column, columns = grid_ids(origins[:, 1].numpy())
    row, rows = grid_ids(origins[:, 2].numpy())
    assert (columns, rows) == (100, 100)
    old = torch.arange(200) * 10_000 // 200
    assert len(np.unique(column[old])) == 2  # the aliasing: two ribbons
    drawn = source.drawn_rays(200)
    assert drawn.numel() == 200 and torch.unique(drawn).numel() == 200
    assert len(np.unique(column[drawn])) == 100 and len(np.unique(row[drawn])) == 100
    share = math.sqrt(1.0 / 200)  # the side of a drawn ray's share of the cross-section
    assert covering_radius(origins[:, 1:], origins[drawn, 1:]) <= 1.2 * share
    assert covering_radius(origins[:, 1:], origins[old, 1:]) > 6 * share
    # Even in every quarter: 50 each, give or take a few.
    quarter = 2 * (origins[drawn, 1] > 0).long() + (origins[drawn, 2] > 0).long()
    assert torch.bincount(quarter, minlength=4).tolist() == pytest.approx([50] * 4, abs=3)


@pytest.mark.parametrize("size, rays", [((1.0, 1.0), 10_000), ((3.0, 1.0), 10_000), ((20.0, 20.0), 4000),
                                        ((1.0, 0.0), 500)])
@pytest.mark.parametrize("k", [3, 50, 150, 1000])
def test_drawn_grid_rays_are_distinct_stratified_and_cover_the_beam(size, rays, k):
    source = CollimatedSource([1.0, 2.0, 3.0], [0.0, 0.0, 1.0], size=size, rays=rays)
    origins = source.emit(F64).origin
    m = origins.shape[0]
    column, columns = grid_ids(origins[:, 0].numpy())
    row, rows = grid_ids(origins[:, 1].numpy())
    drawn = source.drawn_rays(k)
    assert drawn.numel() == min(k, m) and torch.unique(drawn).numel() == drawn.numel()
    assert bool((drawn[1:] > drawn[:-1]).all()) and 0 <= int(drawn.min()) and int(drawn.max()) < m
    # Stratified across: k picks reach min(k, columns) columns; down: every row once k >= 1.9 rows.
    assert len(np.unique(column[drawn])) == min(k, columns)
    if k >= 1.9 * rows:
        assert len(np.unique(row[drawn])) == rows
    w, h = size
    cell = math.hypot(w / columns, h / rows)
    share = math.sqrt(w * h / k) if h > 0 else w / k
    assert covering_radius(origins[:, :2], origins[drawn, :2]) <= 1.7 * share + cell


@pytest.mark.parametrize("make", [lambda m: ConeSource([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 3.0, rays=m),
                                  lambda m: ConeSource([0.0, 0.0, 0.0], [0.0, 0.6, 0.8], 40.0, rays=m),
                                  lambda m: PointSource([0.0, 0.0, 0.0], rays=m)], ids=["cone 3", "cone 40", "point"])
@pytest.mark.parametrize("k", [10, 50, 400])
def test_drawn_cone_and_point_rays_cover_the_directions_evenly(make, k):
    source = make(20_000)
    directions = source.emit(F64).direction
    axis = getattr(source, "direction", torch.tensor([0.0, 0.0, 1.0])).to(F64)
    half = getattr(source, "half_angle", 180.0)
    one_minus_cos = 1.0 - math.cos(math.radians(half))
    drawn = source.drawn_rays(k)
    assert drawn.numel() == k and torch.unique(drawn).numel() == k
    # No direction is farther from a drawn one than about a drawn ray's share of the solid angle.
    share = math.sqrt(2 * math.pi * one_minus_cos / k)
    assert covering_radius(directions, directions[drawn]) <= 1.25 * share
    # Stratified in solid angle: each of 5 rings of equal solid angle about the axis holds k / 5.
    if half < 180.0:
        fraction = (1.0 - directions[drawn] @ axis) / one_minus_cos
        rings = torch.bincount((fraction * 5).long().clamp(max=4), minlength=5)
        assert rings.tolist() == pytest.approx([k / 5] * 5, abs=1 + 0.01 * k)


def test_a_scene_shares_the_drawn_rays_among_its_sources_side_by_side():
    beam = dict(center=[0.0, 0.0, -5.0], direction=[0.0, 0.0, 1.0], size=(2.0, 1.0))
    sources = [ConeSource([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 3.0, rays=20_000, wavelength=w) for w in (460.0, 550.0)]
    sources += [CollimatedSource(rays=5003, **beam), CollimatedSource(rays=5003, wavelength=640.0, **beam)]
    scene = Scene(sources, [])
    counts = [s.emitted() for s in sources]
    assert counts[2] == counts[3] == 5000  # the grid rounds 5003 to 100 columns x 50 rows
    starts = np.cumsum([0] + counts)
    drawn = scene.drawn_rays(150)
    assert drawn.numel() == 150 and bool((drawn[1:] > drawn[:-1]).all())
    per_source = np.histogram(drawn.numpy(), bins=starts)[0]
    expected = 150 * np.array(counts) / sum(counts)
    assert np.abs(per_source - expected).max() < 1 and per_source.sum() == 150
    # Two sources emitting the same rays draw different ones (every colour shows).
    rays = torch.cat([s.emit(F64).direction if i < 2 else s.emit(F64).origin for i, s in enumerate(sources)])
    first, second = drawn[(drawn >= starts[0]) & (drawn < starts[1])], drawn[(drawn >= starts[1]) & (drawn < starts[2])]
    assert float(torch.cdist(rays[first], rays[second]).min()) > 1e-6
    third, fourth = drawn[(drawn >= starts[2]) & (drawn < starts[3])], drawn[drawn >= starts[3]]
    assert float(torch.cdist(rays[third], rays[fourth]).min()) > 1e-6
    assert scene.drawn_rays(0).numel() == 0 and scene.drawn_rays(10 ** 9).numel() == sum(counts)
    with pytest.raises(ValueError, match="k: expected a number of drawn rays"):
        scene.drawn_rays(-1)


def test_trace_keeps_the_paths_of_the_given_ray_ids():
    from core.detector import Detector

    scene = Scene([ConeSource([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 5.0, rays=3000)], [],
                  detector=Detector([0.0, 0.0, 3.0], [0.0, 0.0, -1.0], (4.0, 4.0), (8, 8)))
    ids = scene.drawn_rays(40)
    paths = trace(scene, keep_paths=ids, dtype=F64).paths
    assert torch.equal(torch.unique(paths.ray), ids) and len(paths) == 40  # one segment each, to the detector
    directions = scene.emit(F64).direction[paths.ray]
    np.testing.assert_allclose((paths.end - paths.start) / (paths.end - paths.start).norm(dim=1, keepdim=True),
                               directions, atol=1e-12)
    assert len(trace(scene, keep_paths=40).paths) == 40  # a count, as before


# ------------------------------------------------------------------ the collimated beam's up
@pytest.mark.parametrize("direction, across", [([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]), ([-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]),
                                               ([0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]), ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0]),
                                               ([1.0, 1.0, 0.5], [-1.0, 1.0, 0.0])])
def test_a_collimated_beams_width_runs_horizontally(direction, across):
    """A beam of size (1, 0) is a line of rays across its width: for a beam that is not
    vertical it lies level (one z for every ray) and perpendicular to the beam; a vertical
    beam's width runs along x."""
    line = CollimatedSource([0.5, -1.0, 2.0], direction, size=(1.0, 0.0), rays=11).emit(F64).origin
    spread = line[-1] - line[0]
    across = torch.tensor(across, dtype=F64) / torch.tensor(across, dtype=F64).norm()
    np.testing.assert_allclose(spread / spread.norm(), across, atol=1e-12)
    assert float(spread.norm()) == pytest.approx(1.0 * 10 / 11, rel=1e-12)  # the outer rays sit half a cell in
    tall = CollimatedSource([0.5, -1.0, 2.0], direction, size=(0.0, 1.0), rays=11).emit(F64).origin
    height = tall[-1] - tall[0]
    if abs(direction[2]) < 0.99 * np.linalg.norm(direction):
        assert float(height[2]) > 0  # the height rises
    # A given `up` still wins: the height runs along it.
    up = CollimatedSource([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], size=(0.0, 1.0), rays=5, up=[0.0, 1.0, 0.0]).emit(F64).origin
    np.testing.assert_allclose((up[-1] - up[0]) / (up[-1] - up[0]).norm(), [0.0, 1.0, 0.0], atol=1e-12)


# ------------------------------------------------------------------ the detector's picture
TWO_LASERS = """\
[scene]
name = "two lasers"

[[source]]
type = "collimated"
center = [-0.4, 0.0, -5.0]
direction = [0.0, 0.0, 1.0]
size = [0.1, 0.1]
rays = 400
wavelength = 460.0
power = 1.0

[[source]]
type = "collimated"
center = [0.4, 0.0, -5.0]
direction = [0.0, 0.0, 1.0]
size = [0.1, 0.1]
rays = 400
wavelength = 640.0
power = 0.7

[[element]]  # a dispersive window at normal incidence: the rays carry their wavelengths, undeviated
name = "window"
shape = "lens"
position = [0.0, 0.0, -2.0]
axis = [0.0, 0.0, 1.0]
diameter = 4.0
surfaces = [{ radius = inf }, { radius = inf }]
thickness = [1.0]
glass = ["N-BK7"]

[detector]
center = [0.0, 0.0, 2.0]
normal = [0.0, 0.0, -1.0]
size = [2.0, 2.0]
resolution = [32, 32]
up = [0.0, 1.0, 0.0]
"""


def read_png(path):
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image.convert("RGB")).astype(np.float64)


def test_the_detector_image_colours_each_wavelength_and_says_its_scale(tmp_path):
    from odak_blender import pipeline
    from odak_blender.blender._color import wavelength_to_rgb

    path = tmp_path / "lasers.toml"
    path.write_text(TWO_LASERS)
    summary = pipeline.run(str(path), out=str(tmp_path / "color"), render=False, quiet=True)
    picture = read_png(tmp_path / "color" / "detector.png")
    # The same trace, here: each wavelength's own image.
    result = trace(load_scene(path))
    spectral = {round(w, 1): im.double().numpy() for w, im in result.spectral.items()}
    assert sorted(spectral) == [460.0, 640.0]
    # The 460 nm beam is at x = -0.4, i.e. toward +right (right = up x normal = -x): the right half.
    assert spectral[460.0][:, :16].sum() == 0 and spectral[640.0][:, 16:].sum() == 0
    blue, red = wavelength_to_rgb(460.0), wavelength_to_rgb(640.0)
    scale = max(spectral[460.0].max() * blue.max(), spectral[640.0].max() * red.max())
    expected = 255 * (spectral[460.0][..., None] * blue + spectral[640.0][..., None] * red) / scale
    assert np.abs(picture - expected).max() <= 0.5 + 1e-6  # 8-bit rounding
    assert picture.max() == 255
    for half, color in ((picture[:, 16:], blue), (picture[:, :16], red)):
        brightest = half.reshape(-1, 3)[half.reshape(-1, 3).max(1).argmax()]
        np.testing.assert_allclose(brightest / brightest.max(), color / color.max(), atol=1.5 / brightest.max())
    assert summary["detector"]["mode"] == "color" and summary["detector"]["wavelengths_nm"] == [460.0, 640.0]
    assert summary["detector"]["scale_w_per_px"] == pytest.approx(scale, rel=1e-5)
    with open(tmp_path / "color" / "summary.json") as stream:
        assert json.load(stream)["detector"] == summary["detector"]
    # Plain intensity: grey, the power over its peak.
    path.write_text(TWO_LASERS + '\n[render]\ndetector_image = "intensity"\n')
    summary = pipeline.run(str(path), out=str(tmp_path / "grey"), render=False, quiet=True)
    grey = read_png(tmp_path / "grey" / "detector.png")
    image = spectral[460.0] + spectral[640.0]
    assert (grey[..., 0] == grey[..., 1]).all() and (grey[..., 1] == grey[..., 2]).all()
    assert np.abs(grey[..., 0] - 255 * image / image.max()).max() <= 0.5 + 1e-6
    assert summary["detector"] == {"mode": "intensity", "scale_w_per_px": pytest.approx(image.max(), rel=1e-5),
                                   "wavelengths_nm": []}


def test_one_wavelength_is_coloured_and_unseen_light_is_white():
    from odak_blender.blender._color import detector_rgb, wavelength_to_rgb

    image = np.zeros((4, 5))
    image[1, 2], image[3, 4] = 2.0, 0.5
    np.testing.assert_allclose(detector_rgb(image, [550.0]), image[..., None] * wavelength_to_rgb(550.0))
    np.testing.assert_allclose(detector_rgb(image, [1064.0]), np.repeat(image[..., None], 3, -1))  # infrared: white
    np.testing.assert_allclose(detector_rgb(image), np.repeat(image[..., None], 3, -1))


def test_new_render_keys_are_read_and_checked(tmp_path):
    good = load_scene("odak_blender/scenes/default.toml")
    assert good.render["world"] == "studio" and good.render["denoise"] is True
    assert good.render["detector_image"] == "color" and good.render["clamp"] == 4.0
    assert load_scene("odak_blender/scenes/achromat.toml").render["world_up"] == (1.0, 0.0, 0.0)
    base = TWO_LASERS + "\n[render]\n"
    for line, fragment in (('world = "sky"', "render.world"), ('detector_image = "rgb"', "render.detector_image"),
                           ("world_up = [0.0, 0.0, 0.0]", "render.world_up"), ("denoise = 1", "render.denoise"),
                           ("clamp = -1.0", "render.clamp")):
        path = tmp_path / "bad.toml"
        path.write_text(base + line + "\n")
        with pytest.raises(SceneFileError, match=fragment.replace(".", r"\.")):
            load_scene(path)


# ------------------------------------------------------------------ Blender: the world and the render settings
@pytest.fixture
def blender():
    pytest.importorskip("bpy", reason="Blender as a Python module (pip install bpy==5.0.1)")
    from odak_blender import blender

    blender.empty_scene()
    return blender


def _spheres_render(blender, tmp_path, style):
    """A mirror ball and a glass ball before the camera, 96 x 54 px: the pixels and each ball's silhouette."""
    import core
    from core.camera import PinholeCamera

    scene = blender.empty_scene(background=(0.3, 0.32, 0.36))
    blender.set_background((0.3, 0.32, 0.36), scene=scene, style=style)
    balls = {"mirror": (torch.tensor([-0.8, 0.0, 0.0]), blender.mirror_material()),
             "glass": (torch.tensor([0.8, 0.0, 0.0]), blender.glass_material(1.5))}
    for center, material in balls.values():
        blender.add_sphere(core.Sphere(center, 0.6), material=material)
    camera = PinholeCamera((96, 54), fov=60.0, position=[0.0, -4.0, 0.5], look_at=[0.0, 0.0, 0.0], up=[0.0, 0.0, 1.0])
    blender.add_camera(camera)
    pixels = blender.read_image(blender.render(tmp_path / f"{style}.png", samples=4, resolution=(96, 54)))[..., :3]
    rays = camera.rays()
    masks = {name: core.Sphere(center, 0.6).intersect(rays).mask.reshape(54, 96).numpy() for name, (center, _) in balls.items()}
    return pixels, masks


def test_the_studio_world_lets_glass_and_mirrors_be_seen(blender, tmp_path):
    world = blender.set_background((0.3, 0.32, 0.36), style="studio")
    nodes = world.node_tree.nodes
    assert {"Elevation", "Studio ramp", "Panels", "Background"} <= set(nodes.keys())
    stops = nodes["Studio ramp"].color_ramp.elements
    from odak_blender.blender._scene import STUDIO_RAMP

    assert [round(s.position, 4) for s in stops] == [round((h + 1) / 2, 4) for h, _ in STUDIO_RAMP]
    np.testing.assert_allclose([tuple(s.color)[:3] for s in stops], [np.multiply((0.3, 0.32, 0.36), f) for _, f in STUDIO_RAMP],
                               rtol=1e-6)
    assert nodes["Background"].inputs["Color"].links[0].from_node.name == "Studio colour"
    assert world.cycles.sampling_method == "NONE" and world["odak_style"] == "studio"
    with pytest.raises(ValueError, match="style: expected one of"):
        blender.set_background(style="sky")
    contrast = {}
    for style in ("uniform", "studio"):
        pixels, masks = _spheres_render(blender, tmp_path, style)
        background = pixels[~(masks["mirror"] | masks["glass"])]
        contrast[style] = {"background": float(background.mean(1).std())}
        for name, mask in masks.items():
            inside = pixels[erode(mask)].mean(0)
            ring = pixels[erode(_grow(mask, 4) & ~_grow(mask, 1))].mean(0)
            contrast[style][name] = float(np.abs(inside - ring).max() + pixels[erode(mask)].mean(1).std())
    # A uniform world: the background is flat, and the mirror ball shows nothing but it.
    assert contrast["uniform"]["background"] < 0.01 and contrast["uniform"]["mirror"] < 0.02
    # The studio: a background with structure (floor, horizon, sky), both balls stand out.
    assert contrast["studio"]["background"] > 0.05
    assert contrast["studio"]["mirror"] > 0.08 and contrast["studio"]["glass"] > 0.08


def _grow(mask, steps):
    out = mask.copy()
    for _ in range(steps):
        grown = out.copy()
        grown[1:] |= out[:-1]
        grown[:-1] |= out[1:]
        grown[:, 1:] |= out[:, :-1]
        grown[:, :-1] |= out[:, 1:]
        out = grown
    return out


def noise(pixels):
    """(mean |brightness - the median of its 5 x 5 neighbourhood|, how many pixels are brighter
    than that median by more than 0.05): grain and bright speckles (and, a little, edges)."""
    lum = pixels[..., :3].mean(-1)
    window = np.lib.stride_tricks.sliding_window_view(np.pad(lum, 2, mode="edge"), (5, 5))
    deviation = lum - np.median(window.reshape(*lum.shape, 25), -1)
    return float(np.abs(deviation).mean()), int((deviation > 0.05).sum())


def test_built_scenes_render_denoised_clamped_in_the_studio_with_a_coloured_detector(blender, tmp_path):
    from odak_blender import build

    scene = load_scene("odak_blender/scenes/default.toml")
    for source in scene.sources:
        source.count = 3000
    result = trace(scene, keep_paths=scene.drawn_rays(30))
    build.build_scene(scene, result, resolution=(128, 96))
    import bpy

    made = bpy.context.scene
    assert made.cycles.use_denoising and made.cycles.denoiser == "OPENIMAGEDENOISE"
    assert made.cycles.sample_clamp_indirect == pytest.approx(4.0)
    assert made.world["odak_style"] == "studio"
    # The detector shows the colours of detector.png: the spectral images through the colour map.
    from odak_blender.blender._color import detector_picture

    texture = bpy.data.images[bpy.data.objects["detector"]["odak_image"]]
    width, height = texture.size
    shown = np.empty(width * height * 4, dtype=np.float32)
    texture.pixels.foreach_get(shown)
    shown = shown.reshape(height, width, 4)[::-1, :, :3]
    expected = detector_picture(result, scene.sources)[0]
    np.testing.assert_allclose(shown, expected, atol=1e-6)
    assert np.abs(shown[..., 0] - shown[..., 2]).max() > 0.1  # not grey
    # The render: the denoiser stays on (render's denoise=None keeps the scene's setting), and
    # rendering the same frame with neither denoiser nor clamp leaves it grainier, with more bright speckles.
    clean = blender.read_image(blender.render(tmp_path / "clean.png", samples=4, seed=1))
    assert made.cycles.use_denoising
    blender.configure_cycles(made, samples=4, seed=1, denoise=False, clamp=0.0)
    raw = blender.read_image(blender.render(tmp_path / "raw.png", samples=4, seed=1))
    assert not made.cycles.use_denoising and made.cycles.sample_clamp_indirect == 0.0
    (grain, bright), (raw_grain, raw_bright) = noise(clean), noise(raw)
    print(f"\n128x96 px, 4 samples: mean deviation from the local median {grain:.4f} denoised and clamped, "
          f"{raw_grain:.4f} neither; pixels 0.05 above it {bright} and {raw_bright}")
    assert grain < 0.6 * raw_grain and bright < 0.6 * raw_bright
    # Off on request: `[render] denoise = false`, `world = "uniform"`.
    scene.render.update(denoise=False, world="uniform", clamp=0.0)
    build.build_scene(scene, result, resolution=(96, 72))
    made = bpy.context.scene
    assert not made.cycles.use_denoising and made.world["odak_style"] == "uniform"
    assert made.cycles.sample_clamp_indirect == 0.0
