"""The scene model and the tracer against closed-form optics."""
import math

import pytest
import torch

from core import materials
from core.detector import Detector
from core.ray import Rays
from core.scene import Element, Scene, trace
from core.geometry import prism_triangles, rectangle_triangles
from core.sources import CollimatedSource, ConeSource, PointSource, cap_directions
from core.surfaces import Plane, Sphere, Triangles


def test_nbk7_index_matches_the_datasheet():
    # SCHOTT N-BK7: n_d = 1.51680 (587.56 nm), n_F = 1.52238 (486.13 nm), n_C = 1.51432 (656.27 nm).
    glass = materials.glass("n-bk7")
    for wavelength, n in ((587.56, 1.51680), (486.13, 1.52238), (656.27, 1.51432)):
        assert abs(float(glass.index(torch.tensor(wavelength, dtype=torch.float64))) - n) < 2e-5
    # Malitson's fused silica: n_d = 1.4585.
    assert abs(float(materials.glass("fused-silica").index(torch.tensor(587.56, dtype=torch.float64))) - 1.4585) < 1e-4
    with pytest.raises(ValueError, match="glass"):
        materials.glass("unobtainium")


def test_cone_directions_fill_the_cone_evenly():
    axis = torch.tensor([0.3, -0.2, 0.9], dtype=torch.float64)
    d = cap_directions(20000, 10.0, axis, torch.float64)
    unit = axis / axis.norm()
    cosines = d @ unit
    assert torch.allclose(d.norm(dim=1), torch.ones(20000, dtype=torch.float64))
    assert cosines.min() >= math.cos(math.radians(10.0)) - 1e-12
    # Uniform in solid angle: the fraction inside 5 degrees is the ratio of cap areas.
    inner = float((cosines >= math.cos(math.radians(5.0))).double().mean())
    expected = (1 - math.cos(math.radians(5.0))) / (1 - math.cos(math.radians(10.0)))
    assert abs(inner - expected) < 1e-3
    # The mean direction is the axis.
    mean = d.mean(0)
    assert torch.allclose(mean / mean.norm(), unit, atol=1e-4)  # the spiral is even to O(1/N)


def test_point_source_is_isotropic_and_collimated_source_is_parallel():
    rays = PointSource([1.0, 2.0, 3.0], rays=4000, power=2.0).emit(torch.float64)
    assert torch.allclose(rays.direction.mean(0), torch.zeros(3, dtype=torch.float64), atol=1e-3)
    assert abs(float(rays.power.sum()) - 2.0) < 1e-12
    assert torch.all(rays.origin == torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    beam = CollimatedSource([0.0, 0.0, -1.0], [0.0, 0.0, 1.0], size=(2.0, 1.0), rays=200).emit(torch.float64)
    assert torch.all(beam.direction == torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    assert float(beam.origin[:, 0].abs().max()) < 1.0 and float(beam.origin[:, 1].abs().max()) < 0.5
    assert len(beam) == 200


def test_ball_lens_paraxial_focus_matches_the_thick_lens_formula():
    # Effective focal length of a ball lens from its centre: f = n D / (4 (n - 1)) (Hecht, Optics, 5th ed., 6.2).
    n, radius = 1.5, 1.0
    f = n * 2 * radius / (4 * (n - 1))
    ball = Element("ball", Sphere([0.0, 0.0, 0.0], radius), "refract", n)
    scene = Scene([], [ball], max_bounces=4)
    heights = torch.tensor([1e-3, 2e-3, 4e-3], dtype=torch.float64)
    origin = torch.stack((heights, torch.zeros(3, dtype=torch.float64), torch.full((3,), -5.0, dtype=torch.float64)), -1)
    rays = Rays(origin, torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(3, 3).contiguous())
    result = trace(scene, rays=rays, keep_paths=3, dtype=torch.float64)
    last = result.paths
    # The segments leaving the ball: where they cross the axis.
    out = last.start[-3:], last.end[-3:]
    d = out[1] - out[0]
    z_cross = out[0][:, 2] - out[0][:, 0] * d[:, 2] / d[:, 0]
    assert torch.allclose(z_cross, torch.full_like(z_cross, f), rtol=0, atol=2e-5)
    assert result.stats["escaped_rays"] == 3


def test_prism_minimum_deviation_matches_the_formula():
    # At minimum deviation D = 2 asin(n sin(A / 2)) - A for apex angle A (Hecht, 5.5.1).
    n = 1.5
    apex = math.radians(60.0)
    expected = 2 * math.asin(n * math.sin(apex / 2)) - apex
    best = math.inf
    for tilt in torch.linspace(15.0, 45.0, 121, dtype=torch.float64):
        t = math.radians(float(tilt))
        prism = Triangles(prism_triangles([0.0, 0.0, 0.0], 2.0, 1.0, axis=(0.0, 0.0, 1.0), up=(math.sin(t), math.cos(t), 0.0)).double())
        rays = Rays(torch.tensor([[-3.0, 0.0, 0.0]], dtype=torch.float64), torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64))
        result = trace(Scene([], [Element("prism", prism, "refract", n)], max_bounces=4), rays=rays, keep_paths=1, dtype=torch.float64)
        p = result.paths
        if result.stats["tir_rays"] or len(p) != 3:
            continue
        d = p.end[-1] - p.start[-1]
        best = min(best, abs(math.atan2(float(d[1]), float(d[0]))))
    assert abs(best - expected) < 1e-4


def test_power_is_conserved_and_the_detector_sees_what_arrives():
    detector = Detector([0.0, 0.0, 3.0], [0.0, 0.0, -1.0], (4.0, 4.0), (32, 32))
    scene = Scene([ConeSource([0.0, 0.0, -4.0], [0.0, 0.0, 1.0], half_angle=8.0, rays=5000, power=3.0)],
                  [Element("ball", Sphere([0.0, 0.0, 0.0], 1.0), "refract", materials.glass("N-BK7"))], detector=detector)
    result = trace(scene)
    s = result.stats
    assert abs(s["emitted_power"] - 3.0) < 1e-5
    assert s["power_balance_error"] < 1e-6
    assert abs(float(result.image.sum()) - s["detected_power"]) < 1e-5
    assert s["detected_rays"] + s["escaped_rays"] + s["absorbed_rays"] + s["lost_rays"] == 5000
    assert s["max_surface_residual"] < 1e-5


def test_total_internal_reflection_becomes_reflection():
    # A ray inside glass meeting the face at 60 degrees (beyond the 41.8 degree critical angle of n = 1.5).
    face = Element("face", Plane([0.0, 0.0, 0.0], [0.0, 0.0, 1.0]), "refract", 1.5)
    angle = math.radians(60.0)
    rays = Rays(torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64),
                torch.tensor([[math.sin(angle), 0.0, math.cos(angle)]], dtype=torch.float64))
    scene = Scene([], [face], max_bounces=2, ambient_index=1.0)
    # The ray starts inside the glass: tell the tracer by tracing from a medium of 1.5 via a thin wrapper.
    result = trace(Scene([], [face], max_bounces=2, ambient_index=1.5), rays=rays, keep_paths=1, dtype=torch.float64)
    assert result.stats["tir_rays"] == 0  # from glass (ambient 1.5) into the element's 1.5: no contrast
    face_out = Element("face", Plane([0.0, 0.0, 0.0], [0.0, 0.0, -1.0]), "refract", 1.0)
    result = trace(Scene([], [face_out], max_bounces=2, ambient_index=1.5), rays=rays, keep_paths=1, dtype=torch.float64)
    assert result.stats["tir_rays"] == 1
    d = result.paths.end[-1] - result.paths.start[-1]
    d = d / d.norm()
    assert torch.allclose(d, torch.tensor([math.sin(angle), 0.0, -math.cos(angle)], dtype=torch.float64), atol=1e-12)
    del scene


def test_mirror_rectangle_and_plane_reflect_as_the_law_says():
    mirror = Element("mirror", Triangles(rectangle_triangles([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], (2.0, 2.0)).double()), "reflect")
    rays = Rays(torch.tensor([[-1.0, 0.0, 1.0]], dtype=torch.float64), torch.tensor([[1.0, 0.0, -1.0]], dtype=torch.float64) / math.sqrt(2))
    result = trace(Scene([], [mirror]), rays=rays, keep_paths=1, dtype=torch.float64)
    d = result.paths.end[-1] - result.paths.start[-1]
    assert torch.allclose(result.paths.start[-1], torch.zeros(3, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(d / d.norm(), torch.tensor([1.0, 0.0, 1.0], dtype=torch.float64) / math.sqrt(2), atol=1e-12)


def test_prism_is_closed_with_outward_normals():
    tris = prism_triangles([1.0, 2.0, 3.0], 2.0, 1.5, axis=(0.0, 0.0, 1.0), up=(0.0, 1.0, 0.0)).double()
    normals = torch.linalg.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    # Divergence theorem: the volume from the outward normals equals the prism's (sqrt(3)/4 a^2 L).
    volume = float((tris[:, 0] * normals).sum() / 6.0)
    assert abs(volume - math.sqrt(3) / 4 * 4.0 * 1.5) < 1e-6  # built in float32, the default dtype
    # Each edge is shared by exactly two faces, in opposite directions.
    edges = {}
    for t in tris.tolist():
        for i in range(3):
            a, b = tuple(t[i]), tuple(t[(i + 1) % 3])
            edges[(a, b)] = edges.get((a, b), 0) + 1
    assert all(edges.get((b, a)) == 1 for (a, b) in edges)


def test_gradients_reach_the_optics_through_the_detector():
    # Move a lens sideways: the detector's centroid moves, and autograd says by how much.
    x = torch.tensor(0.0, dtype=torch.float64, requires_grad=True)
    detector = Detector([0.0, 0.0, 2.0], [0.0, 0.0, -1.0], (3.0, 3.0), (64, 64))
    center = torch.stack((x, torch.zeros((), dtype=torch.float64), torch.zeros((), dtype=torch.float64)))
    scene = Scene([CollimatedSource([0.0, 0.0, -3.0], [0.0, 0.0, 1.0], size=(0.6, 0.6), rays=400)],
                  [Element("ball", Sphere(center, 1.0), "refract", 1.5)], detector=detector)
    result = trace(scene, dtype=torch.float64)
    columns = torch.arange(64, dtype=torch.float64)
    centroid = (result.image.sum(0) * columns).sum() / result.image.sum()
    centroid.backward()
    assert x.grad is not None and torch.isfinite(x.grad)
    # Finite difference of the same quantity.
    def at(shift):
        c = torch.tensor([shift, 0.0, 0.0], dtype=torch.float64)
        s = Scene(scene.sources, [Element("ball", Sphere(c, 1.0), "refract", 1.5)], detector=detector)
        img = trace(s, dtype=torch.float64).image
        return float((img.sum(0) * columns).sum() / img.sum())
    h = 1e-4
    numeric = (at(h) - at(-h)) / (2 * h)
    assert abs(float(x.grad) - numeric) < 1e-3 * max(1.0, abs(numeric))


def test_kept_paths_never_exceed_the_request_and_an_empty_scene_is_refused():
    detector = Detector([0.0, 0.0, 3.0], [0.0, 0.0, -1.0], (4.0, 4.0), (8, 8))
    for rays, keep in ((20000, 300), (1000, 7), (10, 10), (5, 50)):
        scene = Scene([ConeSource([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], half_angle=5.0, rays=rays)], [], detector=detector)
        paths = trace(scene, keep_paths=keep).paths
        kept = torch.unique(paths.ray)
        assert len(kept) == min(keep, rays)  # every ray lands on the detector: one segment each
        assert len(paths) == len(kept)
    with pytest.raises(ValueError, match="no optical element and no detector"):
        trace(Scene([PointSource([0.0, 0.0, 0.0], rays=10)], []))


def test_per_wavelength_images_are_the_traces_of_each_wavelength_alone():
    """A trace of three wavelengths keeps one detector image each (`spectral`); each equals
    the image of its source traced alone, and they sum to the trace's image. Two sources of
    one wavelength, apart, share an image."""
    import copy

    from core.scene_file import load_scene
    from odak_blender.pipeline import builtin_scenes

    scene = load_scene(builtin_scenes()["achromat"])
    for source in scene.sources:
        source.count = 900
    scene.sources.append(copy.copy(scene.sources[0]))  # 486.1 nm again, after the others
    with torch.no_grad():
        result = trace(scene, dtype=torch.float64)
        assert sorted(result.spectral) == pytest.approx([486.1, 587.6, 656.3])
        assert torch.allclose(sum(result.spectral.values()), result.image, rtol=0, atol=1e-15)
        for wavelength, image in result.spectral.items():
            alone = copy.copy(scene)
            alone.sources = [s for s in scene.sources if abs(s.wavelength - wavelength) < 1e-6]
            reference = trace(alone, dtype=torch.float64).image  # each source carries its own power
            assert torch.allclose(image, reference, rtol=1e-12, atol=1e-15)
