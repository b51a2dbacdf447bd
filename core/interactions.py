"""What happens where a ray meets an element: small interaction objects.

Each has a `kind` ('refract', 'reflect', 'absorb', 'detect') and `apply(bounce, rows)`,
which reads the rays and hits of `rows` (indices into the bounce's rays) and writes what
becomes of them into the bounce (`core.tracer.Bounce`): new directions, media, whether
they go on, and the power they leave with the tracer's accounts. The trace loop knows
only this interface.
"""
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
    tracer.counts["tir"] += tir.sum()
    if not tracer.fresnel:
        return tir
    R, _, _, _ = kernels.fresnel(cos_i, cos_t, torch.as_tensor(n1), torch.as_tensor(n2))
    if tracer.fresnel_mode == "weight":
        if rows is None:
            raise ValueError("rows: fresnel_mode 'weight' needs the rows whose power it weighs")
        power = tracer.power.index_select(0, rows)
        kept = torch.where(tir, power, power * (1.0 - R))
        tracer.totals["reflected"] = tracer.totals["reflected"] + (power - kept).sum()
        tracer.power = tracer.power.index_put((rows,), kept)
        return tir
    reflected = tir | (tracer.uniform(tir.numel(), R) < R.detach())
    tracer.counts["fresnel_reflected"] += (reflected & ~tir).sum()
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
            bounce.skip(rows[~hit.front & ~reflected])


class Reflect(Interaction):
    """A perfect mirror (either side)."""

    kind = "reflect"

    def apply(self, bounce, rows, hit):
        bounce.set(rows, direction=kernels.reflect_direction(bounce.direction.index_select(0, rows), hit.normal))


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
        bounce.tracer.detect(self.detector, rows, hit.point, bounce.power_of(rows))


INTERACTIONS = {"refract": Refract, "reflect": Reflect, "absorb": Absorb, "detect": Detect}
