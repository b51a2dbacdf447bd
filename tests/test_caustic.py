"""Caustic design (core.caustic): the transport start's parts against closed forms (the map and
its potential, smooth and creased), the crease's dark gap on a traced image,
a designed caustic of a bright square checked on an independent trace with fresh rays, the
power balance of the lens and receiver, and the gradients of a traced image with respect
to the control heights against central finite differences (float64)."""
import math

import pytest
import torch

from core.caustic import (D_LINE, design, design_rays, image_figures, make_scene, transport_map,
                          transport_potential)
from core.materials import glass
from core.scene import trace

F64 = torch.float64
SQUARE = (10, 26, 36, 52)  # rows 10..25, columns 36..51 of a 64 x 64 target: 16 x 16 pixels, off centre


def square_target():
    t = torch.zeros(64, 64, dtype=F64)
    r0, r1, c0, c1 = SQUARE
    t[r0:r1, c0:c1] = 1.0
    return t


def test_transport_potential_of_two_squares_is_the_affine_brenier_potential():
    """The beam over a 50 mm square onto a uniform 20 mm square centred at (5, -3) mm of a
    60 mm receiver: the Brenier map is x -> (5, -3) + 0.4 x, so the potential, whose
    gradient is x - T(x), is f = 0.3 |x|^2 - 5 x + 3 y up to a constant (closed form). The
    light's displacement -grad f, by central differences of f at the nodes of a 65 x 65
    face, meets T(x) - x within a cell of the receiver's grid over the inner 80 % (the
    tempered blur pulls the outermost cells inwards), and to a fifth of a cell in the mean."""
    n = 128
    c = ((torch.arange(n, dtype=F64) + 0.5) / n - 0.5) * 60.0
    Y, X = torch.meshgrid(-c, c, indexing="ij")
    target = ((X - 5).abs() < 10) & ((Y + 3).abs() < 10)
    f = transport_potential(target.to(F64), 50.0, 65, 60.0, resolution=64)
    assert f.shape == (65, 65)
    nodes = torch.linspace(-25.0, 25.0, 65, dtype=F64)
    spacing = float(nodes[1] - nodes[0])
    fy, fx = torch.gradient(f, spacing=(spacing, spacing))  # rows along y (rising), columns along x
    y, x = nodes.view(-1, 1), nodes.view(1, -1)
    ex, ey = 5 + 0.4 * x - x, -3 + 0.4 * y - y  # T(x) - x
    inner = (slice(7, -7), slice(7, -7))
    pixel = 60.0 / 64
    for got, want in ((-fx, ex.expand(65, 65)), (-fy, ey.expand(65, 65))):
        error = (got - want)[inner].abs()
        assert float(error.max()) < pixel and float(error.mean()) < 0.2 * pixel


def two_bars(m=64):
    """A 50 mm receiver, m x m pixels: bright columns for |x| in (10, 20) mm, black elsewhere."""
    c = ((torch.arange(m, dtype=F64) + 0.5) / m - 0.5) * 50.0
    return (((c.abs() > 10) & (c.abs() < 20)).to(F64)).view(1, -1).expand(m, m).clone()


def test_transport_potential_is_creased_where_the_map_jumps():
    """Two bright bars with a black gap between them: the beam's left half must go to the
    left bar and its right half to the right one (the 1-D monotone map, closed form:
    T(x) = -10 + 0.4 x for x < 0, 10 + 0.4 x for x > 0), so the map jumps by 20 mm at x = 0
    and the potential f = 0.3 x^2 - 10 |x| has a crease there. On a face of 512 nodes
    (0.1 mm apart, x = 0 halfway between two; the transport's cells are 0.78 mm) the displacement between neighbouring
    nodes, by forward differences of f, sends light into the gap (|T| < 9.2 mm, a cell
    short of the bars) from the one interval that holds x = 0 and from no other, and meets
    the closed form within a receiver cell away from the bars' outer ends."""
    f = transport_potential(two_bars(), 50.0, 512, resolution=64)
    nodes = torch.linspace(-25.0, 25.0, 512, dtype=F64)
    spacing = float(nodes[1] - nodes[0])
    mid = 0.5 * (nodes[1:] + nodes[:-1])  # the intervals' midpoints along x
    T = mid - (f[:, 1:] - f[:, :-1]) / spacing  # [512 rows, 511 intervals]
    cell = 50.0 / 64
    in_gap = (T.abs() < 10 - cell).any(0)
    assert int(in_gap.sum()) == 1 and float(mid[in_gap].abs().max()) < spacing
    want = torch.where(mid < 0, -10 + 0.4 * mid, 10 + 0.4 * mid)
    away = (mid.abs() > spacing) & (mid.abs() < 22)
    assert float((T - want)[:, away].abs().max()) < cell


def test_a_creased_face_leaves_the_gap_dark():
    """The transport start alone (no Adam steps) for the two bars, traced with fresh rays
    through the real refraction: on the default face (8 control heights per target pixel)
    under 0.6 % of the light lands in the gap (a pixel in from each side; 0.40 % measured),
    and more than 4 times that on a face of one control height per pixel (3.2 %): the
    B-spline rounds the crease over about two control cells, and the light of that strip
    is swept across the gap, so the spill falls as 1 / grid."""
    fine = design(two_bars(), rays=65536, steps=0, seed=3)
    coarse = design(two_bars(), grid=64, rays=65536, steps=0, seed=3)
    assert fine.heights.shape == (512, 512) and coarse.heights.shape == (64, 64)
    c = ((torch.arange(64, dtype=F64) + 0.5) / 64 - 0.5) * 50.0
    gap = c.abs() < 10 - 50.0 / 64

    def dark(d):
        return float(d.image[:, gap].sum() / d.image.sum())

    assert dark(fine) < 0.006 and dark(coarse) > 4 * dark(fine), (dark(fine), dark(coarse))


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
    with pytest.raises(ValueError, match="refine"):
        design(torch.ones(8, 8), steps=0, grid=8, refine=9)
    assert D_LINE > 0
