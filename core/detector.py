"""A differentiable detector: a rectangle that accumulates ray power into an image."""
import math

import torch

from . import _checks, compiled, kernels
from .geometry import orthonormal_frame, rectangle_corners
from .ray import Hit, Rays
from .surfaces.base import Surface, Tessellation


MAX_SIDE = 8192
MAX_PIXELS = MAX_SIDE * MAX_SIDE  # a detector image beyond this is refused up front


class Detector(Surface):
    """A `size = (width, height)` rectangle centred at `center`, facing along `normal`,
    with an image of `resolution = (W, H)` pixels. Row 0 is the `up` edge; columns run
    along `right = up x normal`: the image reads as seen from the side the normal
    points to (normal +z, up +y: x to the right, y up, as a camera looking down -z).
    """

    kind = "detector"

    FIELDS = ("binning", "huygens")

    def __init__(self, center, normal, size, resolution, up=None, field=None, huygens_distance=None):
        self.center = _checks.points(_checks.geometry(center, "center"), "center")[0]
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
        if width * height > MAX_PIXELS:
            raise ValueError(f"resolution: {width}x{height} is {width * height:,} pixels; the limit is {MAX_PIXELS:,} "
                             f"({MAX_SIDE}x{MAX_SIDE}, an image of {MAX_PIXELS * 8 / 2 ** 30:.1f} GiB in float64)")
        self.resolution = (width, height)
        if field is not None and field not in self.FIELDS:
            raise ValueError(f"field: expected one of {', '.join(map(repr, self.FIELDS))} or None (chosen by the scene), "
                             f"got {field!r}")
        if huygens_distance is not None and (isinstance(huygens_distance, bool) or not isinstance(huygens_distance, (int, float))
                                             or not huygens_distance > 0):
            raise ValueError(f"huygens_distance: expected a number > 0 (scene units), got {huygens_distance!r}")
        self.field, self.huygens_distance = field, None if huygens_distance is None else float(huygens_distance)

    def corners(self):
        """The four corners `[4, 3]`: bottom-left, bottom-right, top-right, top-left."""
        return rectangle_corners(self.center, self.normal, self.size, self.up)

    def intersect(self, rays: Rays, leaving=None) -> Hit:
        """Hits on the rectangle (either side), found in its own frame (right, up, normal)."""
        if compiled.wanted(len(rays), rays.origin, rays.direction, self.center, self.normal, self.size):
            t, point, mask, front, residual = compiled.plane_hits(self, rays.origin, rays.direction)
            index = torch.zeros_like(mask, dtype=torch.long) if kernels.allof(mask) else torch.where(mask, 0, -1)
            hit = Hit(t, point, self.normal.expand_as(point), mask, front, index)
            hit.residual = residual
            return hit
        frame = torch.stack((self.right, self.up, self.normal), 1)
        rel = rays.origin - self.center
        o, d = rel @ frame, rays.direction @ frame
        den = d[:, 2]
        ok = den != 0
        t = -o[:, 2] / torch.where(ok, den, 1.0)
        # A start closer than the rounding of its coordinates is on the plane (leaving it);
        # where every t is beyond the largest such rounding, no ray's own need be formed.
        tolerance = kernels.SELF_HIT_ULPS * kernels.eps(rays.origin)
        far, span = t.detach(), rel.detach()
        if not (kernels.host_reads() and span.numel()
                and float(far.min()) > tolerance * max(float(span.max()), -float(span.min()))):
            ok = ok & (t > tolerance * kernels.inf_norm(rel))
        if not kernels.allof(ok):
            t = torch.where(ok, t, 0.0)
        x, y = torch.addcmul(o[:, 0], t, d[:, 0]), torch.addcmul(o[:, 1], t, d[:, 1])
        mask = ok & (x.abs() <= self.size[0] / 2) & (y.abs() <= self.size[1] / 2)
        front = den < 0
        if kernels.allof(mask):  # every ray lands: nothing to mask
            point = rays.at(t)
            return Hit(t, point, self.normal.expand_as(point), mask, front, torch.zeros_like(mask, dtype=torch.long))
        point = rays.at(torch.where(mask, t, 0.0))
        index = torch.where(mask, 0, -1)
        return Hit(torch.where(mask, t, float("inf")), point, self.normal.expand_as(point), mask, mask & front, index)

    def pixel_coordinates(self, points):
        """Continuous pixel coordinates `(column, row)` `[m]` of points on the plane;
        pixel centres sit at integers, (0, 0) the top-left pixel's centre."""
        local = (points - self.center) @ torch.stack((self.right, self.up), 1)
        x, y = local[:, 0], local[:, 1]
        width, height = self.resolution
        column = (x / self.size[0] + 0.5) * width - 0.5
        row = (0.5 - y / self.size[1]) * height - 0.5
        return column, row

    def splat(self, points, power, group=None, groups=1):
        """Accumulate `power` `[m]` at `points` `[m, 3]` into an `[H, W]` image by bilinear splatting.

        Differentiable with respect to the points (through the weights) and the power.
        Power that falls beyond the outermost pixel centres is shared with the pixels that
        exist only, so a ray on the rectangle always deposits its whole power. With `group`
        `[m]` (integers below `groups`) each point goes into the image of its group: the
        result is then `[groups, H, W]`.
        """
        if compiled.wanted(points.shape[0], points, power, self.center, self.normal, self.size):
            return compiled.splat(self, points, power, group, groups)
        width, height = self.resolution
        column, row = self.pixel_coordinates(points)
        column = column.clamp(0, width - 1)
        row = row.clamp(0, height - 1)
        c0 = column.detach().floor().clamp(max=max(width - 2, 0))
        r0 = row.detach().floor().clamp(max=max(height - 2, 0))
        fc, fr = column - c0, row - r0
        c0, r0 = c0.long(), r0.long()
        image = torch.zeros(groups * height * width, dtype=power.dtype, device=power.device)
        base = r0 * width + c0
        if group is not None:
            base = base + group * (height * width)
        # The neighbours right and below (clamped only for an image one pixel wide or high).
        right, down = (1 if width > 1 else 0), (width if height > 1 else 0)
        top, bottom, left = power * (1 - fr), power * fr, 1 - fc
        # (in place: the image is this call's own, and index_add_'s gradient needs none of it)
        for offset, weight in ((0, top * left), (right, top * fc), (down, bottom * left), (down + right, bottom * fc)):
            image.index_add_(0, base + offset if offset else base, weight)
        return image.view(height, width) if group is None else image.view(groups, height, width)

    def pixel_centers(self):
        """The centres of the pixels `[H, W, 3]` (row 0 the `up` edge, columns along `right`)."""
        width, height = self.resolution
        like = dict(dtype=self.center.dtype, device=self.center.device)
        x = ((torch.arange(width, **like) + 0.5) / width - 0.5) * self.size[0]
        y = (0.5 - (torch.arange(height, **like) + 0.5) / height) * self.size[1]
        return self.center + x.view(1, -1, 1) * self.right + y.view(-1, 1, 1) * self.up

    def splat_field(self, points, direction, amplitude, opl, k, group=None, groups=1):
        """Coherent binning: the complex amplitudes of rays landing at `points` `[m, 3]`, each
        `amplitude * exp(i k (opl + d . (c - p)))` at the centre c of each of the four pixels
        its bilinear weights reach (the ray as a local plane wave along its `direction` d:
        the phase is the pixel centre's, not the landing point's). `amplitude`, `opl`, `k`
        `[m]`. Returns the real and imaginary parts `[2, groups, H, W]` (sums of weights x
        amplitudes; `Tracer.fields` scales them). k opl is reduced modulo 2 pi first, in the
        trace's dtype. Differentiable as `splat`."""
        width, height = self.resolution
        local = (points - self.center) @ torch.stack((self.right, self.up), 1)
        x, y = local[:, 0], local[:, 1]
        column = ((x / self.size[0] + 0.5) * width - 0.5).clamp(0, width - 1)
        row = ((0.5 - y / self.size[1]) * height - 0.5).clamp(0, height - 1)
        c0 = column.detach().floor().clamp(max=max(width - 2, 0))
        r0 = row.detach().floor().clamp(max=max(height - 2, 0))
        fc, fr = column - c0, row - r0
        along_x, along_y = direction @ self.right, direction @ self.up
        base_phase = torch.remainder(k * opl, 2.0 * math.pi)
        re = torch.zeros(groups * height * width, dtype=amplitude.dtype, device=amplitude.device)
        im = torch.zeros_like(re)
        base = r0.long() * width + c0.long()
        if group is not None:
            base = base + group * (height * width)
        dc1, dr1 = (1 if width > 1 else 0), (1 if height > 1 else 0)
        for dc, dr, weight in ((0, 0, (1 - fr) * (1 - fc)), (dc1, 0, (1 - fr) * fc), (0, dr1, fr * (1 - fc)),
                               (dc1, dr1, fr * fc)):
            xc = ((c0 + dc + 0.5) / width - 0.5) * self.size[0]
            yc = (0.5 - (r0 + dr + 0.5) / height) * self.size[1]
            phase = base_phase + k * ((xc - x) * along_x + (yc - y) * along_y)
            a = weight * amplitude
            index = base + (dc + dr * width)
            re = re.index_add(0, index, a * torch.cos(phase))
            im = im.index_add(0, index, a * torch.sin(phase))
        return torch.stack((re, im)).view(2, groups, height, width)

    def residual(self, points, index=None):
        return ((points - self.center) @ self.normal).abs()

    def bounds(self):
        c = self.corners()
        return c.amin(0), c.amax(0)

    def tessellate(self, detail=None):
        return Tessellation(self.corners().detach().double().cpu(), torch.tensor([[0, 1, 2], [0, 2, 3]]), None)
