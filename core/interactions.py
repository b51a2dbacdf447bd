"""What happens where a ray meets an element: small interaction objects.

Each has a `kind` ('refract', 'reflect', 'absorb', 'detect', 'focus': an ideal lens) and
`apply(bounce, rows)`, which reads the rays and hits of `rows` (indices into the bounce's
rays) and writes what becomes of them into the bounce (`core.tracer.Bounce`): new
directions, media, whether they go on, and the power they leave with the tracer's
accounts. The trace loop knows only this interface.
"""
import math

import torch

from . import kernels


def refract_rows(bounce, rows, normal, n_from, n_to):
    """Snell's law at `rows` (unit normals `[k, 3]` of either orientation) from index
    `n_from` into `n_to` `[k]`, with total internal reflection and, when the scene asks for
    it, Fresnel reflection chosen by Russian roulette (a fixed seed per trace): returns
    `(direction [k, 3], reflected [k] bool)`. Power is unchanged either way: a ray is
    reflected with probability R, so the expected power splits as R and T = 1 - R."""
    d = bounce.direction.index_select(0, rows)
    out, tir, cos_i, cos_t = kernels.refract_unit(d, normal, n_from, n_to)
    reflected = fresnel_choice(bounce.tracer, tir, cos_i, cos_t, n_from, n_to, rows)
    if reflected is tir:
        return out, tir
    mirror = kernels.reflect_direction(d, normal)
    return torch.where((reflected & ~tir).unsqueeze(-1), mirror, out), reflected


def fresnel_choice(tracer, tir, cos_i, cos_t, n1, n2, rows=None):
    """Which rays reflect at a refracting surface: those under total internal reflection
    and, when the scene asks for Fresnel, each other one with probability R (unpolarized)
    by the trace's seeded roulette. Counts both in the tracer; returns `tir` itself when
    Fresnel is off. With the scene's `fresnel_mode = "weight"` no ray is chosen: each
    transmitted ray of `rows` (the tracer's rows of these rays) keeps the fraction T = 1 - R
    of its power, and the reflected R goes to the `reflected` account, not followed (the
    expected transmitted power, without the roulette's noise; ghost light is left out)."""
    tracer.count("tir", tir)
    if not tracer.fresnel:
        return tir
    R, _, _, _ = kernels.fresnel(cos_i, cos_t, torch.as_tensor(n1), torch.as_tensor(n2))
    if tracer.fresnel_mode == "weight":
        if rows is None:
            raise ValueError("rows: fresnel_mode 'weight' needs the rows whose power it weighs")
        power = tracer.power.index_select(0, rows)
        kept = torch.where(tir, power, power * (1.0 - R))
        if tracer.active is not None:
            kept = torch.where(tracer.active, kept, power)
        tracer.totals["reflected"] = tracer.totals["reflected"] + (power - kept).sum()
        tracer.power = tracer.power.index_put((rows,), kept)
        return tir
    reflected = tir | (tracer.uniform(tir.numel(), R) < R.detach())
    tracer.count("fresnel_reflected", reflected & ~tir)
    return reflected


class Interaction:
    """What every interaction has: a `kind`, `register(media)` (the media it needs),
    `on(surface)` (itself for the element with its surface cast, see Element.to) and
    `apply(bounce, rows, hit)`."""

    kind = None
    material = None  # what a refracting interaction refracts into

    def register(self, media):
        pass

    def on(self, surface):
        return self

    def apply(self, bounce, rows, hit):
        raise NotImplementedError


class Refract(Interaction):
    """Refraction into the element's material through its front (the side its normals
    face) and out into the ambient medium through its back; see `refract_rows`."""

    kind = "refract"

    def __init__(self, material):
        self.material = material
        self.medium = None  # the id the tracer gives the material

    def register(self, media):
        self.medium = media.add(self.material)

    def apply(self, bounce, rows, hit):
        n_from = bounce.index(rows)
        into = torch.where(hit.front, torch.full_like(hit.index, self.medium), torch.zeros_like(hit.index))
        n_to = bounce.index(rows, into)
        direction, reflected = refract_rows(bounce, rows, hit.normal, n_from, n_to)
        bounce.set(rows, direction=direction, medium=torch.where(reflected, bounce.medium.index_select(0, rows), into),
                   leaving=hit.index)
        if bounce.element_surface.convex:
            # A ray that leaves a convex solid outward never meets it again on this segment.
            bounce.skip(rows, ~hit.front & ~reflected)


class Reflect(Interaction):
    """A perfect mirror (either side)."""

    kind = "reflect"

    def apply(self, bounce, rows, hit):
        bounce.set(rows, direction=kernels.reflect_direction(bounce.direction.index_select(0, rows), hit.normal))
        bounce.add_phase(rows, math.pi)  # a perfect conductor's r = -1 (coherent traces)


class Absorb(Interaction):
    """The ray ends here; its power is counted as absorbed."""

    kind = "absorb"

    def apply(self, bounce, rows, hit):
        bounce.stop(rows, "absorbed")


class Detect(Interaction):
    """The ray ends on the detector; its power is counted and splatted into the image."""

    kind = "detect"

    def __init__(self, detector):
        self.detector = detector

    def on(self, surface):
        return Detect(surface)

    def apply(self, bounce, rows, hit):
        bounce.stop(rows, "detected")
        bounce.tracer.detect(self.detector, rows, hit.point, bounce.power_of(rows), bounce)


def ideal_lens_bend(points, directions, center, normal, focal_length):
    """A perfect thin lens of focal length f at the plane through `center` [3] with
    `normal` [3]: the rays of unit `directions` [k, 3] meeting it at `points` [k, 3] ->
    `(directions [k, 3], delta_opl [k])`. Torch only: differentiable in everything.

    Per ray the lens axis `a` is the normal oriented along its travel (rays come from
    either side). The ray's focus on the back focal plane is F = C + f (d_perp / (d.a) + a)
    = C + f d / (d.a), where the undeviated chief ray through the centre C with the same
    direction meets that plane. f > 0: the ray goes on towards F; f < 0: away from the
    virtual F (in front of the lens), along P - F.

    delta_opl, the optical path the lens adds (geometric; times the index around it for
    the optical path), with s = sign(f):  Delta(P) = s (|F - C| - |F - P|) - d.(P - C).
    f > 0: a plane wave of direction d reaches P with path d.(P - C) (from its wavefront
    through C), then |F - P| to F: d.(P - C) + Delta + |F - P| = |F - C| for every P, so
    its rays arrive at F in phase (perfect imaging, at any tilt). f < 0: after the lens
    the wave should be a sphere about the virtual F: the path at a point Q = P + t u of the
    outgoing ray (u = (P - F) / |P - F|, so |Q - F| = |P - F| + t) must be K + |Q - F|;
    with d.(P - C) + Delta + t = K + |P - F| + t and K = -|F - C| (Delta(C) = 0):
    Delta = |F - P| - |F - C| - d.(P - C), the expression above with s = -1. Either way
    Delta(C) = 0: the chief ray's path is unchanged."""
    f = torch.as_tensor(focal_length, dtype=directions.dtype, device=directions.device)
    center = center.to(directions.dtype)
    normal = normal.to(directions.dtype)
    d = directions
    dn = kernels.dot3(d, normal)
    side = torch.where(dn < 0, -torch.ones_like(dn), torch.ones_like(dn))
    along = (dn * side).unsqueeze(-1)  # d.a > 0
    focus = center + f * d / along  # C + f (d_perp / (d.a) + a)
    sign = torch.sign(f)
    towards = sign * (focus - points)
    out = kernels.normalize(towards)
    delta = sign * (kernels.safe_norm(focus - center) - kernels.safe_norm(focus - points)) - kernels.dot3(d, points - center)
    return out, delta


class Focus(Interaction):
    """A perfect thin lens of `focal_length` f (a number or a 0-d tensor; > 0 converging,
    < 0 diverging, 0 a ValueError) on a plane surface (its `point` and `normal`): every
    ray is turned towards (away from) its point of the back focal plane and, where the
    trace tracks optical paths, given the path that makes the lens perfect
    (`ideal_lens_bend`, times the index of the medium around it). The medium is unchanged."""

    kind = "focus"

    def __init__(self, focal_length, center=None, normal=None):
        if isinstance(focal_length, torch.Tensor):
            if focal_length.numel() != 1 or not focal_length.is_floating_point():
                raise ValueError(f"focal_length: expected a non-zero number or a 0-d float tensor, got {focal_length!r}")
            value = float(focal_length.detach())
            focal_length = focal_length.reshape(())
        elif isinstance(focal_length, bool) or not isinstance(focal_length, (int, float)):
            raise ValueError(f"focal_length: expected a non-zero number, got {focal_length!r}")
        else:
            value = focal_length = float(focal_length)
        if not math.isfinite(value) or value == 0:
            raise ValueError(f"focal_length: expected a finite non-zero number (> 0 converging, < 0 diverging), got {value!r}")
        self.focal_length, self.center, self.normal = focal_length, center, normal

    def on(self, surface):
        # (f as a tensor beside the surface's: made here, once, not in each bounce)
        f = self.focal_length
        if not (isinstance(f, torch.Tensor) and f.dtype == surface.point.dtype and f.device == surface.point.device):
            f = torch.as_tensor(f, dtype=surface.point.dtype, device=surface.point.device)
        return Focus(f, surface.point, surface.normal)

    def bend(self, points, directions):
        """`ideal_lens_bend` at this lens: `(directions [k, 3], delta_opl [k])`."""
        return ideal_lens_bend(points, directions, self.center, self.normal, self.focal_length)

    def apply(self, bounce, rows, hit):
        direction, delta = self.bend(hit.point, bounce.direction.index_select(0, rows))
        bounce.set(rows, direction=direction, leaving=hit.index)
        bounce.add_path(rows, bounce.index(rows) * delta)

    def __repr__(self):
        return f"Focus({float(torch.as_tensor(self.focal_length).detach()):g})"


INTERACTIONS = {"refract": Refract, "reflect": Reflect, "absorb": Absorb, "detect": Detect}
