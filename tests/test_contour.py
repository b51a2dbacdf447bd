"""Marching cubes to a stated error (core/surfaces/contour.py), checked against closed forms:
a sphere and a torus, whose true distances and normals are known exactly."""
import math
import time

import numpy as np
import pytest
import torch

pytest.importorskip("skimage", reason="scikit-image (marching cubes)")

from core.surfaces import Tessellation  # noqa: E402
from core.surfaces import contour as contour_module  # noqa: E402
from core.surfaces.contour import contour  # noqa: E402

CENTER = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
RADIUS = 0.7
MAJOR, MINOR = 1.0, 0.3


def sphere(p):
    return ((p - CENTER) ** 2).sum(1) - RADIUS ** 2


def sphere_distance(p):
    return ((p - CENTER).norm(dim=1) - RADIUS).abs()


def sphere_normal(p):
    return (p - CENTER) / (p - CENTER).norm(dim=1, keepdim=True)


SPHERE_BOX = (CENTER - RADIUS, CENTER + RADIUS)  # tight: the surface touches every face of the box


def torus(p):
    rho = torch.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2)
    return (rho - MAJOR) ** 2 + p[:, 2] ** 2 - MINOR ** 2


def torus_distance(p):
    rho = p[:, :2].norm(dim=1)
    return (torch.sqrt((rho - MAJOR) ** 2 + p[:, 2] ** 2) - MINOR).abs()


def torus_normal(p):
    rho = p[:, :2].norm(dim=1, keepdim=True)
    core = torch.cat((MAJOR * p[:, :2] / rho, torch.zeros_like(rho)), 1)  # nearest point of the core circle
    return (p - core) / (p - core).norm(dim=1, keepdim=True)


TORUS_BOX = (torch.tensor([-1.35, -1.35, -0.35]), torch.tensor([1.35, 1.35, 0.35]))


def angles(a, b):
    """Angles (rad) between unit vectors, accurate for tiny angles too."""
    return 2 * torch.atan2((a - b).norm(dim=1), (a + b).norm(dim=1))


def check_closed_outward(drawn):
    v, f = drawn.vertices, drawn.faces.numpy()
    edges = np.sort(np.concatenate((f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]])), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all(), f"{(counts != 2).sum()} edges not shared by exactly two faces"
    # directed edges: each once (consistent winding), so the closed mesh has an inside and an outside
    directed = np.concatenate((f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]))
    assert len(np.unique(directed, axis=0)) == len(directed)
    tri = v[drawn.faces]
    volume = float((tri[:, 0] * torch.linalg.cross(tri[:, 1], tri[:, 2])).sum()) / 6
    assert volume > 0
    return volume


def centroid_distances(drawn, distance):
    return distance(drawn.vertices[drawn.faces].mean(1))


@pytest.mark.parametrize("bound", [3e-2, 3e-3, 3e-4])
def test_sphere_within_the_bound(bound):
    drawn = contour(sphere, SPHERE_BOX, bound)
    assert isinstance(drawn, Tessellation) and drawn.vertices.dtype == torch.float64
    assert drawn.error is not None and drawn.error <= bound
    assert float(sphere_distance(drawn.vertices).max()) < 1e-9
    assert float(centroid_distances(drawn, sphere_distance).max()) <= bound
    assert float(angles(drawn.normals, sphere_normal(drawn.vertices)).max()) < 1e-6
    volume = check_closed_outward(drawn)
    assert volume == pytest.approx(4 / 3 * math.pi * RADIUS ** 3, rel=10 * bound / RADIUS)


def test_torus_at_several_bounds():
    found = []
    for bound in (1e-2, 1e-3, 3e-4):
        start = time.perf_counter()
        drawn = contour(torus, TORUS_BOX, bound)
        seconds = time.perf_counter() - start
        assert drawn.error <= bound, (bound, drawn.error, contour_module.last_report)
        assert float(torus_distance(drawn.vertices).max()) < 1e-9
        true_centroid = float(centroid_distances(drawn, torus_distance).max())
        assert true_centroid <= bound
        assert float(angles(drawn.normals, torus_normal(drawn.vertices)).max()) < 1e-6
        check_closed_outward(drawn)
        found.append((bound, drawn.vertices.shape[0], drawn.error, true_centroid, seconds))
        print(f"torus bound {bound:.0e}: {drawn.vertices.shape[0]} vertices, {drawn.faces.shape[0]} faces, "
              f"measured {drawn.error:.3e}, true centroid max {true_centroid:.3e}, {seconds:.3f} s, "
              f"grids {contour_module.last_report['grids']}")
    counts = [v for _, v, _, _, _ in found]
    assert counts == sorted(counts) and len(set(counts)) == len(counts)  # more vertices for a tighter bound


def test_the_measure_is_the_triangles_distance():
    """The measured error is the drawn triangles' distance, not the vertices' (which is ~0):
    it agrees with the true distance of points spread over the faces to within the
    sampling and the first-order estimate."""
    drawn = contour(torus, TORUS_BOX, 2e-3)
    tri = drawn.vertices[drawn.faces]
    weights = torch.distributions.Dirichlet(torch.ones(3, dtype=torch.float64)).sample((16,))  # [16, 3]
    points = torch.einsum("kj,fjc->fkc", weights, tri).reshape(-1, 3)
    true = float(torus_distance(torch.cat((points, tri.mean(1)))).max())
    assert 0.5 * drawn.error < true <= 1.05 * drawn.error


def test_max_cells_reached_reports_the_larger_error():
    drawn = contour(torus, TORUS_BOX, 1e-6, max_cells=24)
    assert drawn.error > 1e-6  # the bound could not be met: the measured error says by how much
    assert float(centroid_distances(drawn, torus_distance).max()) <= drawn.error * 1.05
    assert contour_module.last_report["within"] is False and contour_module.last_report["cells"] == 24


def test_without_projection_vertices_stay_on_the_grid_edges():
    projected = contour(sphere, SPHERE_BOX, 1e-2, project=True)
    raw = contour(sphere, SPHERE_BOX, 1e-2, project=False)
    assert float(sphere_distance(raw.vertices).max()) > 1e-6 > float(sphere_distance(projected.vertices).max())
    assert raw.error >= float(sphere_distance(raw.vertices).max()) * 0.99
    np.testing.assert_allclose(raw.normals.norm(dim=1).numpy(), 1.0, atol=1e-12)


def test_no_sign_change_names_bounds():
    with pytest.raises(ValueError, match=r"bounds: F does not change sign on a \d+\^3 grid over bounds"):
        contour(sphere, (torch.tensor([2.0, 2.0, 2.0]), torch.tensor([3.0, 3.0, 3.0])), 1e-3)
    with pytest.raises(ValueError, match="does not change sign"):
        contour(lambda p: (p ** 2).sum(1) + 1.0, (torch.zeros(3) - 1, torch.ones(3)), 1e-3)


def test_bad_arguments():
    with pytest.raises(ValueError, match="error: expected a positive"):
        contour(sphere, SPHERE_BOX, 0.0)
    with pytest.raises(ValueError, match=r"bounds: expected lo and hi of shape \[3\]"):
        contour(sphere, (torch.zeros(2), torch.ones(2)), 1e-3)
    with pytest.raises(ValueError, match="bounds: expected finite lo < hi"):
        contour(sphere, (torch.ones(3), torch.zeros(3)), 1e-3)
    with pytest.raises(ValueError, match="max_cells: expected an integer"):
        contour(sphere, SPHERE_BOX, 1e-3, max_cells=1)
    with pytest.raises(ValueError, match=r"function: expected F of shape \[\d+\]"):
        contour(lambda p: sphere(p)[:, None], SPHERE_BOX, 1e-3)
    with pytest.raises(TypeError, match="function: expected a torch tensor"):
        contour(lambda p: sphere(p).numpy(), SPHERE_BOX, 1e-3)


def test_without_autograd_central_differences():
    """F computed outside torch's autograd (NumPy, or under no_grad): grad F by central differences."""
    drawn = contour(lambda p: torch.as_tensor(np.asarray(sphere(p.detach()))), SPHERE_BOX, 1e-3)
    assert contour_module.last_report["gradient"] == "central differences"
    assert drawn.error <= 1e-3
    assert float(sphere_distance(drawn.vertices).max()) < 1e-9
    assert float(angles(drawn.normals, sphere_normal(drawn.vertices)).max()) < 1e-8
    contour(sphere, SPHERE_BOX, 1e-3)
    assert contour_module.last_report["gradient"] == "autograd"
