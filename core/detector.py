"""A differentiable detector: a rectangle that accumulates ray power into an image."""
import torch

from . import _checks, kernels
from .ray import Hit, Rays


def orthonormal_frame(normal, up=None):
    """Unit (right, up, normal) for a plane normal; `up` is a hint for the image's up direction."""
    n = kernels.normalize(normal)
    if up is None:
        up = torch.tensor([0.0, 1.0, 0.0], dtype=n.dtype, device=n.device)
        if abs(float(kernels.dot(up, n))) > 0.99:
            up = torch.tensor([0.0, 0.0, 1.0], dtype=n.dtype, device=n.device) if abs(float(n[2])) < 0.99 else torch.tensor([1.0, 0.0, 0.0], dtype=n.dtype, device=n.device)
    right = torch.linalg.cross(up, n)
    if float(kernels.safe_norm(right)) == 0:
        raise ValueError("up: expected a direction not parallel to the detector normal")
    right = kernels.normalize(right)
    return right, torch.linalg.cross(n, right), n


class Detector:
    """A `size = (width, height)` rectangle centred at `center`, facing along `normal`,
    with an image of `resolution = (W, H)` pixels. Row 0 is the `up` edge; columns run
    along `right = up x normal`: the image reads as seen from the side the normal
    points to (normal +z, up +y: x to the right, y up, as a camera looking down -z).
    """

    def __init__(self, center, normal, size, resolution, up=None):
        self.center = _checks.points(center, "center")[0]
        normal = _checks.points(normal, "normal", like=self.center)[0]
        up = None if up is None else _checks.points(up, "up", like=self.center)[0]
        self.right, self.up, self.normal = orthonormal_frame(normal, up)
        size = _checks.as_tensor(size, "size", like=self.center).reshape(-1)
        if size.shape[0] != 2 or not torch.all(size > 0):
            raise ValueError(f"size: expected two positive numbers (width, height), got {size.tolist()}")
        self.size = size
        try:
            width, height = (int(v) for v in resolution)
        except (TypeError, ValueError):
            raise ValueError(f"resolution: expected two positive integers (W, H), got {resolution!r}") from None
        if width < 1 or height < 1:
            raise ValueError(f"resolution: expected two positive integers (W, H), got {resolution!r}")
        self.resolution = (width, height)

    def corners(self):
        """The four corners `[4, 3]`: bottom-left, bottom-right, top-right, top-left."""
        hw, hh = self.size[0] / 2, self.size[1] / 2
        r, u = self.right * hw, self.up * hh
        return torch.stack((self.center - r - u, self.center + r - u, self.center + r + u, self.center - r + u))

    def intersect(self, rays: Rays) -> Hit:
        """Hits on the rectangle (either side)."""
        t, den = kernels.plane_intersect(rays.origin, rays.direction, self.center, self.normal)
        scale = (rays.origin - self.center).abs().amax(-1)
        ok = (den != 0) & (t > kernels.SELF_HIT_ULPS * kernels.eps(rays.origin) * scale)
        t = torch.where(ok, t, torch.zeros_like(t))
        point = rays.at(t)
        local = point - self.center
        x, y = kernels.dot(local, self.right), kernels.dot(local, self.up)
        mask = ok & (x.abs() <= self.size[0] / 2) & (y.abs() <= self.size[1] / 2)
        t = torch.where(mask, t, torch.full_like(t, float("inf")))
        normal = self.normal.expand_as(point)
        index = torch.where(mask, torch.zeros_like(t, dtype=torch.long), torch.full_like(t, -1, dtype=torch.long))
        return Hit(t, point, normal, mask, mask & (kernels.dot(rays.direction, self.normal) < 0), index)

    def pixel_coordinates(self, points):
        """Continuous pixel coordinates `(column, row)` `[m]` of points on the plane;
        pixel centres sit at integers, (0, 0) the top-left pixel's centre."""
        local = points - self.center
        x, y = kernels.dot(local, self.right), kernels.dot(local, self.up)
        width, height = self.resolution
        column = (x / self.size[0] + 0.5) * width - 0.5
        row = (0.5 - y / self.size[1]) * height - 0.5
        return column, row

    def splat(self, points, power):
        """Accumulate `power` `[m]` at `points` `[m, 3]` into an `[H, W]` image by bilinear splatting.

        Differentiable with respect to the points (through the weights) and the power.
        Power that falls beyond the outermost pixel centres is shared with the pixels that
        exist only, so a ray on the rectangle always deposits its whole power.
        """
        width, height = self.resolution
        column, row = self.pixel_coordinates(points)
        column = column.clamp(0, width - 1)
        row = row.clamp(0, height - 1)
        c0 = column.detach().floor().clamp(max=max(width - 2, 0))
        r0 = row.detach().floor().clamp(max=max(height - 2, 0))
        fc, fr = column - c0, row - r0
        c0, r0 = c0.long(), r0.long()
        image = torch.zeros(height * width, dtype=power.dtype, device=power.device)
        for dr, wr in ((0, 1 - fr), (1, fr)):
            for dc, wc in ((0, 1 - fc), (1, fc)):
                rr = (r0 + dr).clamp(max=height - 1)
                cc = (c0 + dc).clamp(max=width - 1)
                image = image.index_add(0, rr * width + cc, power * (wr * wc))
        return image.view(height, width)

    def image(self, rays: Rays, power=None):
        """Image `[H, W]` of the power of the rays that hit the detector (power defaults to rays.power or 1)."""
        hit = self.intersect(rays)
        if power is None:
            power = rays.power if rays.power is not None else torch.ones(len(rays), dtype=rays.dtype, device=rays.device)
        return self.splat(hit.point[hit.mask], power[hit.mask])
