"""Detector images through the parametric surface and the height field, differentiated with
respect to the surface's parameters and control heights: torch.autograd.gradcheck (float64
finite differences are the truth), some rays missing the surface."""
import torch
from torch.autograd import gradcheck

from core.detector import Detector
from core.elements import Element
from core.ray import Rays
from core.scene import Scene, trace
from core.surfaces.heightfield import Heightfield
from core.surfaces.parametric import Parametric

F64 = torch.float64


def beam(xs, ys, z=1.0, tilt=(0.03, 0.02)):
    """Rays going down from the plane z at the grid of xs x ys, slightly tilted."""
    x, y = torch.meshgrid(torch.tensor(xs, dtype=F64), torch.tensor(ys, dtype=F64), indexing="xy")
    o = torch.stack((x.reshape(-1), y.reshape(-1), torch.full_like(x.reshape(-1), z)), -1)
    d = torch.nn.functional.normalize(torch.tensor([[tilt[0], tilt[1], -1.0]], dtype=F64).expand(len(o), 3), dim=-1)
    m = len(o)
    return Rays(o, d.contiguous(), power=torch.ones(m, dtype=F64), wavelength=torch.full((m,), 550.0, dtype=F64))


def image_through(surface, rays):
    """The reflected rays' image on a detector at z = 2 facing down (rays start below it)."""
    scene = Scene([], [Element("mirror", surface, "reflect")], Detector([0.0, 0.0, 2.0], [0.0, 0.0, -1.0], [6.0, 6.0], (12, 12)))
    return trace(scene, rays=rays, dtype=F64).image


def test_gradcheck_detector_image_with_respect_to_a_parametric_surface_parameter():
    rays = beam([-0.7, -0.2, 0.35, 0.8, 1.4], [-0.6, 0.1, 0.55])  # x = 1.4 misses the [-1, 1] domain

    def image_of(a):
        saddle = Parametric(lambda u, v, a: torch.stack((u, v, a * (u * u - v * v)), -1), (-1.0, 1.0), (-1.0, 1.0), {"a": a})
        return image_through(saddle, rays)

    a = torch.tensor(0.2, dtype=F64, requires_grad=True)
    image = image_of(a)
    assert 0 < float(image.detach().sum()) < len(rays)  # some rays miss the saddle
    assert gradcheck(image_of, (a,), eps=1e-6, atol=1e-5)


def test_gradcheck_detector_image_with_respect_to_control_heights():
    g = torch.Generator().manual_seed(4)
    heights = (0.05 * torch.randn(6, 6, generator=g, dtype=F64)).requires_grad_(True)
    rays = beam([-1.6, -0.9, -0.1, 0.6, 1.3, 2.6], [-1.1, 0.2, 1.0])  # x = 2.6 misses the 4 x 4 field

    def image_of(heights):
        return image_through(Heightfield(heights, (4.0, 4.0), center=(0.0, 0.0, -0.5)), rays)

    image = image_of(heights)
    assert 0 < float(image.detach().sum()) < len(rays)
    assert gradcheck(image_of, (heights,), eps=1e-6, atol=1e-5)
    loss = (image * torch.arange(image.numel(), dtype=F64).reshape(image.shape)).sum()
    (grad,) = torch.autograd.grad(loss, heights)
    assert bool(torch.isfinite(grad).all()) and float(grad.abs().sum()) > 0
