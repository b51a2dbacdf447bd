"""Caustic design (core.caustic): the transport initialisation's parts against closed forms,
a designed caustic of a bright square checked on an independent trace with fresh rays, the
power balance of the lens and receiver, and the gradients of a traced image with respect
to the control heights against central finite differences (float64)."""
import math

import pytest
import torch

from core.caustic import (D_LINE, design, design_rays, image_figures, integrate_gradient, make_scene,
                          transport_map)
from core.materials import glass
from core.scene import trace

F64 = torch.float64
SQUARE = (10, 26, 36, 52)  # rows 10..25, columns 36..51 of a 64 x 64 target: 16 x 16 pixels, off centre


def square_target():
    t = torch.zeros(64, 64, dtype=F64)
    r0, r1, c0, c1 = SQUARE
    t[r0:r1, c0:c1] = 1.0
    return t


def test_integrate_gradient_recovers_a_quadratic():
    """h = a x^2 + b x y + c y^2 on a 9 x 7 grid of unequal spacings: its gradient at the
    nodes integrates back to h up to a constant, to rounding (the midpoint average of a
    quadratic's derivative is its exact difference quotient)."""
    nx, ny, sx, sy = 9, 7, 0.5, 0.7
    x = (torch.arange(nx, dtype=F64) - 4) * sx
    y = (torch.arange(ny, dtype=F64) - 3) * sy
    Y, X = torch.meshgrid(y, x, indexing="ij")
    h = 0.3 * X ** 2 - 0.2 * X * Y + 0.1 * Y ** 2
    gx, gy = 0.6 * X - 0.2 * Y, -0.2 * X + 0.2 * Y
    out = integrate_gradient(gx, gy, (sx, sy))
    assert float(((out - out.mean()) - (h - h.mean())).abs().max()) <= 1e-12


def test_transport_map_between_two_squares_is_the_affine_brenier_map():
    """The uniform beam over a 50 mm square onto a uniform 20 mm square centred at (5, -3) mm
    of a 60 mm receiver: the optimal map is x -> (5, -3) + 0.4 x (closed form: the
    Brenier map between two axis-aligned squares is their affine map). The entropic map
    meets it within a cell of the receiver's grid everywhere (blur about a quarter cell,
    edge cells pulled inwards by the blur) and to a fifth of a cell in the mean (the
    staircase of 0.78 mm source cells onto 0.94 mm target cells)."""
    n = 128
    c = ((torch.arange(n, dtype=F64) + 0.5) / n - 0.5) * 60.0
    Y, X = torch.meshgrid(-c, c, indexing="ij")
    target = ((X - 5).abs() < 10) & ((Y + 3).abs() < 10)
    x, tx, ty = transport_map(target.to(F64), 50.0, 60.0, resolution=64)
    assert x.shape == (64,) and float(x[0]) == pytest.approx(-25 + 25 / 64)
    ex = 5 + 0.4 * x.view(1, -1)
    ey = -3 + 0.4 * x.view(-1, 1)
    pixel = 60.0 / 64
    assert float((tx - ex).abs().max()) < pixel and float((ty - ey).abs().max()) < pixel
    assert float((tx - ex).abs().mean()) < 0.2 * pixel and float((ty - ey).abs().mean()) < 0.2 * pixel


@pytest.fixture(scope="module")
def square_design():
    return design(square_target(), grid=20, rays=16384, steps=4, seed=1, final_rays=16384)


def test_square_target_on_an_independent_trace(square_design):
    """The caustic of a 16 x 16 square off centre, re-traced with fresh rays of another seed
    (not the optimizer's loss): its power centroid lies within 1.5 pixels of the square's
    centre and more than 70% of its power inside the square dilated by 2 pixels."""
    d = square_design
    g = torch.Generator().manual_seed(12345)
    rays = design_rays(90_000, 50.0, 5.0, F64, generator=g)
    image = trace(d.scene, rays=rays, dtype=F64).image
    p = image / image.sum()
    rows = torch.arange(64, dtype=F64).view(-1, 1)
    cols = torch.arange(64, dtype=F64).view(1, -1)
    r0, r1, c0, c1 = SQUARE
    centre = ((c0 + c1 - 1) / 2, (r0 + r1 - 1) / 2)  # (column, row) of the square's centre
    cx, cy = float((p * cols).sum()), float((p * rows).sum())
    assert math.hypot(cx - centre[0], cy - centre[1]) <= 1.5, (cx, cy, centre)
    inside = float(p[r0 - 2:r1 + 2, c0 - 2:c1 + 2].sum())
    assert inside > 0.7, inside
    assert image_figures(image, square_target())["correlation"] > 0.8
    assert len(d.losses) == 4 and d.losses[-1] < d.losses[0]
    assert d.heights.shape == (20, 20) and d.surface.heights.shape == (20, 20)


def test_power_on_receiver_is_power_through_lens(square_design):
    """No Fresnel reflection: every ray through the lens reaches the receiver plane; the
    receiver's power is the beam's (to 1e-9 relative) on the design's receiver, and on a
    smaller one exactly the power of the rays that land inside it, the misses counted."""
    d = square_design
    n_glass = glass("N-BK7")
    g = torch.Generator().manual_seed(7)
    rays = design_rays(20_000, 50.0, 5.0, F64, generator=g)
    per_ray = float(rays.power[0])
    result = trace(d.scene, rays=rays, dtype=F64)
    s = result.stats
    assert s["escaped_rays"] == 0 and s["tir_rays"] == 0 and s["absorbed_rays"] == 0
    assert abs(float(result.image.sum()) - 1.0) <= 1e-9
    # a 14 mm receiver (the square is 12.5 mm wide): some rays miss it; count them ourselves
    surface, small = make_scene(d.heights, 50.0, 300.0, 5.0, n_glass, (64, 64), receiver=14.0)
    out = trace(small, rays=rays, dtype=F64, keep_paths=len(rays))
    ends = out.paths.end
    last = torch.zeros(len(rays), dtype=torch.long)
    last.scatter_reduce_(0, out.paths.ray, torch.arange(len(ends)), reduce="amax", include_self=False)
    tip = ends[last]
    on = (tip[:, 2] - 300.0).abs() < 1e-9
    on &= (tip[:, 0].abs() <= 7.0) & (tip[:, 1].abs() <= 7.0)
    misses = len(rays) - int(on.sum())
    assert misses > 0 and misses == out.stats["escaped_rays"]
    assert abs(float(out.image.sum()) - int(on.sum()) * per_ray) <= 1e-9 * float(out.image.sum())
    assert abs(out.stats["detected_power"] + out.stats["escaped_power"] - 1.0) <= 1e-9


def test_image_gradients_match_finite_differences():
    """d(sum of weights x image)/d(heights) by autograd through the refracting trace against
    central differences, float64, a 6 x 6 grid, fixed rays."""
    g = torch.Generator().manual_seed(5)
    base = torch.rand((6, 6), generator=g, dtype=F64) * 0.3
    rays = design_rays(400, 10.0, 2.0, F64, generator=g)
    weights = torch.rand((16, 16), generator=g, dtype=F64)
    material = glass("N-BK7")

    def score(h):
        _, scene = make_scene(h, 10.0, 40.0, 2.0, material, (16, 16))
        return (trace(scene, rays=rays, dtype=F64).image * weights).sum()

    h = base.clone().requires_grad_(True)
    score(h).backward()
    eps = 1e-6
    for j, i in ((1, 2), (3, 3), (4, 1), (0, 5)):
        up, down = base.clone(), base.clone()
        up[j, i] += eps
        down[j, i] -= eps
        fd = (float(score(up)) - float(score(down))) / (2 * eps)
        ad = float(h.grad[j, i])
        assert abs(ad - fd) <= 1e-5 * max(abs(fd), 1e-3), (j, i, ad, fd)


def test_flat_face_passes_the_beam_straight_through():
    """init='flat' and no steps: a flat face, the beam lands undeviated on a receiver of the
    lens's size, every pixel with its share 1 / (H W) (stratified rays, one per pixel-sized
    cell: the bilinear splat spreads them, to within a few percent in the interior)."""
    d = design(torch.ones(16, 16), grid=8, rays=256 * 64, steps=0, init="flat", seed=2)
    assert d.initial_image is None and d.losses == []
    assert float(d.heights.abs().max()) == 0.0
    assert abs(float(d.image.sum()) - 1.0) <= 1e-12
    inner = d.image[1:-1, 1:-1] * 256
    assert float((inner - 1).abs().max()) < 0.1


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="target"):
        design(torch.zeros(8, 8), steps=0, grid=8)
    with pytest.raises(ValueError, match="init"):
        design(torch.ones(8, 8), steps=0, grid=8, init="random")
    with pytest.raises(ValueError, match="grid"):
        design(torch.ones(8, 8), steps=0, grid=3)
    assert D_LINE > 0
