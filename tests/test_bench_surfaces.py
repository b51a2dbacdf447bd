"""The bench rows of the iterative surfaces (odak_blender/bench_surfaces.py): each surface
against its long-double reference (the torus' quartic, the saddle's and the spline
quadratic's roots) on the bench's own rays, at the default Newton tolerance."""
import numpy as np
import pytest
import torch

from core import Rays
from odak_blender import bench_surfaces as bench


@pytest.mark.parametrize("name, method, make", bench.CASES, ids=["implicit", "parametric", "heightfield"])
@pytest.mark.parametrize("dtype, bound", [(torch.float64, 1e-12), (torch.float32, 1e-4)], ids=["float64", "float32"])
def test_surface_against_its_long_double_reference(name, method, make, dtype, bound):
    surface, o, d, reference_of = make(3000, np.random.default_rng(11))
    surface = surface.to(dtype)
    rays = Rays(torch.from_numpy(o).to(dtype), torch.from_numpy(d).to(dtype))
    with torch.no_grad():
        hit = surface.intersect(rays)
    reference = reference_of(rays.origin, rays.direction)
    assert np.isfinite(reference).mean() > 0.5  # most of the bench's rays hit
    error, differ = bench._error(torch.where(hit.mask, hit.t, torch.full_like(hit.t, float("inf"))), reference)
    assert differ == 0 and error < bound, (name, error, differ)


def test_a_spline_of_a_quadratic_is_the_quadratic_plus_a_constant():
    """The truth the height-field rows rest on, checked on its own: a uniform cubic B-spline
    with control points q(x_i) of a quadratic reproduces q + q'' h^2 / 6 (per axis) away
    from the ends; here against the basis functions summed in NumPy."""
    h = 0.5
    x_nodes = np.arange(-6, 7) * h
    P = 0.3 * x_nodes ** 2
    s = 0.37
    w = np.array([(1 - s) ** 3, 3 * s ** 3 - 6 * s ** 2 + 4, -3 * s ** 3 + 3 * s ** 2 + 3 * s + 1, s ** 3]) / 6
    i = 5  # the cell [x_i, x_i+1], with nodes i-1 .. i+2
    value = (w * P[i - 1:i + 3]).sum()
    x = x_nodes[i] + s * h
    assert value == pytest.approx(0.3 * x * x + 0.3 * h * h / 3, rel=1e-14)
