"""Optical elements: what the tracer traces against.

An element has a name, `register(media)` (it adds the materials it needs to the trace's
table of media), `intersect(rays, leaving) -> Hit` (the nearest hit on any of its
surfaces; `hit.index` names the surface), `interact(bounce, rows, hit)` (what becomes of
the rays that hit it), `residual(points, index)`, `surfaces()` (name, surface pairs, for
drawing) and `to(dtype, device)`.

- `Element`: one surface and one interaction (a glass ball, a mirror, an absorber, the
  detector); a refracting element has its material inside, the ambient medium outside.
- `Lens`: a solid of sag surfaces along one axis with glasses between them and an edge:
  a singlet, a cemented doublet or triplet. Rays that enter through its first surface are
  traced through the rest in order (the element knows its surface order); the others,
  and rays that reflect inside, go surface by surface through the tracer.
- `Stop`: a plane that absorbs everything outside its opening (or openings).
- `IdealLens`: a perfect thin lens on a plane (`core.interactions.Focus`).
"""
import copy
import math

import torch

from . import _checks, compiled, kernels, materials
from .interactions import INTERACTIONS, Absorb, Focus, fresnel_choice, refract_rows
from .surfaces import Circular, Openings, Plane, Rectangular
from .ray import Hit
from .surfaces.base import make_hit
from .surfaces.cylinder import Cylinder
from .surfaces.sag import Sag
from .geometry import revolve

D_LINE = 587.5618  # nm, the helium d line where catalogues quote n_d


class Element:
    """One surface and what happens there: `interaction` 'refract' (needs `material`: an
    index or a `core.materials` glass), 'reflect', 'absorb' or 'detect' (or an interaction
    object from `core.interactions`). `color`: linear RGB for the Blender render only."""

    def __init__(self, name, surface, interaction, material=None, color=None):
        self.name, self.surface, self.color = name, surface, color
        if isinstance(interaction, str):
            if interaction not in INTERACTIONS:
                raise ValueError(f"{name}: interaction: expected one of {', '.join(INTERACTIONS)}, got {interaction!r}")
            if interaction == "refract":
                if material is None:
                    raise ValueError(f"{name}: a refracting element needs a material (an index of refraction or a glass)")
                if isinstance(material, (int, float)):
                    material = materials.Constant(material)
                interaction = INTERACTIONS[interaction](material)
            elif interaction == "detect":
                interaction = INTERACTIONS[interaction](surface)
            else:
                interaction = INTERACTIONS[interaction]()
        self.interaction = interaction
        self.material = interaction.material

    @property
    def kind(self):
        return self.interaction.kind

    def register(self, media):
        self.interaction.register(media)

    def prepare(self, device):
        """Make, before the bounces, what the element's tracing needs on `device` (nothing here)."""

    def materials(self):
        """The materials the element's rays may travel in (its glass, if it refracts)."""
        return [] if self.material is None else [self.material]

    def intersect(self, rays, leaving=None):
        return self.surface.intersect(rays, leaving)

    def interact(self, bounce, rows, hit):
        self.interaction.apply(bounce, rows, hit)

    def residual(self, points, index):
        return self.surface.residual(points, index)

    def surfaces(self):
        return [(self.name, self.surface)]

    def bounds(self):
        """An axis-aligned box `(lo [3], hi [3])` holding the element (inf for an infinite plane)."""
        return self.surface.bounds()

    def drawables(self, detail=None):
        """What the Blender bridge draws: `[(name, material or None, Tessellation)]`."""
        return [(self.name, self.material, self.surface.tessellate(detail))]

    def to(self, dtype=None, device=None):
        out = copy.copy(self)
        out.surface = self.surface.to(dtype, device)
        out.interaction = self.interaction.on(out.surface)
        return out

    def __repr__(self):
        return f"Element({self.name!r}, {type(self.surface).__name__}, {self.kind})"


class Stop(Element):
    """An aperture stop: the plane through `center` with `normal`, absorbing every ray
    outside its opening (a circle of `diameter`, a `size = (w, h)` rectangle) or openings.

    openings: several openings in the stop's plane (x along `right = up x normal`, y along
    `up`, as `Plane` frames them), each `{"center": [x, y], "size": [w, h]}` (a rectangle)
    or `{"center": [x, y], "diameter": D}` (a circle): a ray passes where it is inside any
    of them. Give exactly one of `diameter`, `size` and `openings`. Openings must not
    overlap (`openings[0] and openings[1] overlap`); a wrong opening is a ValueError naming
    it (`name: openings[1].size: ...`). Drawn as a plate with exact holes."""

    def __init__(self, name, center, normal, diameter=None, size=None, up=None, color=None, openings=None):
        given = [key for key, value in (("diameter", diameter), ("size", size), ("openings", openings)) if value is not None]
        if len(given) != 1:
            raise ValueError(f"{name}: give a stop exactly one of 'diameter', 'size' or 'openings', "
                             f"not {' and '.join(repr(k) for k in given) if given else 'none'}")
        if openings is not None:
            opening = _openings(name, openings)
        elif diameter is not None:
            opening = Circular(diameter / 2, outside=True)
        else:
            opening = Rectangular(*size, outside=True)
        super().__init__(name, Plane(center, normal, aperture=opening, up=up), Absorb(), color=color)
        self.opening = opening


def _pair(value, key, positive=False):
    """Two finite numbers (> 0 with `positive`) from a list or tuple, or a ValueError naming `key`."""
    ok = isinstance(value, (list, tuple)) and len(value) == 2 and all(
        not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) and (v > 0 or not positive) for v in value)
    if not ok:
        raise ValueError(f"{key}: expected two {'numbers > 0' if positive else 'finite numbers'}, got {value!r}")
    return float(value[0]), float(value[1])


def _openings(name, openings):
    """A stop's `openings` (dicts with `center` and `size` or `diameter`) as an inverted
    `Openings` aperture; errors name the stop and `openings[i].key`."""
    if not isinstance(openings, (list, tuple)) or not openings:
        raise ValueError(f"{name}: openings: expected a non-empty list of openings "
                         f"({{'center': [x, y], 'size': [w, h]}} or {{'center': [x, y], 'diameter': D}}), got {openings!r}")
    placed = []
    for i, item in enumerate(openings):
        key = f"{name}: openings[{i}]"
        if not isinstance(item, dict):
            raise ValueError(f"{key}: expected a dict with 'center' and 'size' (a rectangle) or 'diameter' (a circle), got {item!r}")
        unknown = sorted(set(item) - {"center", "size", "diameter"})
        if unknown:
            raise ValueError(f"{key}.{unknown[0]}: unknown key; expected center, and size (a rectangle) or diameter (a circle)")
        if "center" not in item:
            raise ValueError(f"{key}.center: missing (required: [x, y] in the stop's plane)")
        center = _pair(item["center"], f"{key}.center")
        if ("size" in item) == ("diameter" in item):
            raise ValueError(f"{key}: give an opening either 'size' [w, h] (a rectangle) or 'diameter' (a circle), "
                             f"not {'both' if 'size' in item else 'neither'}")
        if "size" in item:
            shape = Rectangular(*_pair(item["size"], f"{key}.size", positive=True))
        else:
            d = item["diameter"]
            if isinstance(d, bool) or not isinstance(d, (int, float)) or not (math.isfinite(d) and d > 0):
                raise ValueError(f"{key}.diameter: expected a number > 0, got {d!r}")
            shape = Circular(d / 2)
        placed.append((shape, center))
    try:
        return Openings(placed, outside=True)
    except ValueError as error:
        raise ValueError(f"{name}: {error}") from None


class IdealLens(Element):
    """A perfect thin lens: the plane through `center` with `normal` (a disc of `diameter`,
    infinite if None) where every ray turns as an aberration-free lens of `focal_length`
    f turns it (`core.interactions.Focus`): f > 0 converging, f < 0 diverging (a number or
    a 0-d tensor, differentiable; 0 is a ValueError). Rays pass from either side; the
    medium does not change. In a coherent trace it adds the optical path that makes every
    plane wave's rays meet at their focus in phase. Drawn as a clear disc (a square of
    `detail` where infinite)."""

    def __init__(self, name, center, normal, focal_length, diameter=None, up=None, color=None):
        if diameter is not None:
            if isinstance(diameter, bool) or not isinstance(diameter, (int, float)) or not (math.isfinite(diameter) and diameter > 0):
                raise ValueError(f"{name}: diameter: expected a number > 0 or None (infinite), got {diameter!r}")
        try:
            focus = Focus(focal_length)
        except ValueError as error:
            raise ValueError(f"{name}: {error}") from None
        surface = Plane(center, normal, aperture=None if diameter is None else Circular(diameter / 2), up=up)
        super().__init__(name, surface, focus.on(surface), color=IDEAL_LENS_TINT if color is None else color)
        self.diameter = None if diameter is None else float(diameter)

    @property
    def focal_length(self):
        return self.interaction.focal_length

    def drawables(self, detail=None):
        """The disc (or square) in a clear glass for the render: the lens bends light only
        in the trace; the drawn index is 1, so the render shows it tinted without bending."""
        return [(self.name, IDEAL_LENS_DRAWN, self.surface.tessellate(detail))]


IDEAL_LENS_DRAWN = materials.Constant(1.0)  # an ideal lens's drawn glass: clear, no refraction in the render
IDEAL_LENS_TINT = (0.8, 0.92, 1.0)  # its default tint: a pale blue glass


class Lens(Element):
    """A lens element: sag surfaces along one axis, with the glass between each pair.

    surfaces: a list of `Sag` (any position: they are placed here) or of dicts with
    `radius` (signed, inf or 0 flat), `conic` (default 0) and `aspheric` (A4, A6, ...).
    thickness: the centre thicknesses between consecutive surfaces (one fewer than the
    surfaces). glass: one material per gap (a `core.materials` glass, a name of the
    catalogue, or an index). diameter: the clear diameter of every surface and the edge
    cylinder's. position: the vertex of the first surface; axis: the direction light
    travels. Hit indices: surface j is j, the edge is len(surfaces).
    """

    kind = "refract"
    surface = None  # a solid of several surfaces: see `lens_surfaces` and `edge`

    def __init__(self, name, surfaces, thickness, glass, diameter, position=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0),
                 up=None, color=None):
        self.name, self.color = name, color
        if len(surfaces) < 2:
            raise ValueError(f"{name}: surfaces: expected at least 2 surfaces, got {len(surfaces)}")
        thickness = [thickness] if isinstance(thickness, (int, float)) else list(thickness)
        if len(thickness) != len(surfaces) - 1:
            raise ValueError(f"{name}: thickness: expected {len(surfaces) - 1} centre thicknesses (one per gap "
                             f"between {len(surfaces)} surfaces), got {len(thickness)}")
        glass = list(glass) if isinstance(glass, (list, tuple)) else [glass]
        if len(glass) != len(surfaces) - 1:
            raise ValueError(f"{name}: glass: expected {len(surfaces) - 1} glasses (one per gap), got {len(glass)}")
        self.glasses = [materials.glass(g) if isinstance(g, str) else (materials.Constant(g) if isinstance(g, (int, float)) else g)
                        for g in glass]
        diameter = float(diameter)
        if not diameter > 0:
            raise ValueError(f"{name}: diameter: expected a number > 0, got {diameter}")
        self.diameter = diameter
        position = _checks.points(_checks.geometry(position, "position"), "position")[0]
        axis = kernels.normalize(_checks.points(axis, "axis", like=position)[0])
        self.position, self.axis = position, axis
        self.thickness = [_checks.as_tensor(t, "thickness", like=position).reshape(()) for t in thickness]
        if any(not bool(t >= 0) for t in self.thickness):
            raise ValueError(f"{name}: thickness: expected numbers >= 0, got {[float(t) for t in self.thickness]}")
        R = diameter / 2
        built, z = [], torch.zeros((), dtype=position.dtype, device=position.device)
        for j, s in enumerate(surfaces):
            if j:
                z = z + self.thickness[j - 1]
            try:
                if isinstance(s, Sag):
                    s = {"radius": s.radius_of_curvature, "conic": s.conic, "aspheric": s.aspheric}
                unknown = set(s) - {"radius", "conic", "aspheric"}
                if unknown:
                    raise ValueError(f"unknown key {sorted(unknown)[0]!r}; expected radius, conic, aspheric")
                sag = Sag(s.get("radius", math.inf), s.get("conic", 0.0), s.get("aspheric", ()), position + z * axis,
                          axis, Circular(R), up)
            except ValueError as error:
                raise ValueError(f"{name}: surfaces[{j}]: {error}") from None
            built.append(sag)
        self.lens_surfaces = built

        self._check_no_crossing()
        self.up = up
        self._edge = None
        self.media = None

    @property
    def vertex_z(self):
        """The vertices' z in the lens frame (floats)."""
        out = [0.0]
        for t in self.thickness:
            out.append(out[-1] + kernels.host_float(t))
        return out

    @property
    def edge(self):
        """The edge cylinder at the diameter, from the lowest to the highest rim (rebuilt when
        a radius, conic or thickness changes)."""
        R = self.diameter / 2
        # (the key from the parameters' host copies, `kernels.host_value`: read once per change)
        key = tuple(self.vertex_z) + tuple((kernels.host_float(s.radius_of_curvature), kernels.host_float(s.conic),
                                            tuple(kernels.host_value(s.aspheric))) for s in self.lens_surfaces)
        if self._edge is None or self._edge[0] != key:
            rim = [vz + float(s.sag(torch.tensor(R * R, dtype=self.position.dtype, device=self.position.device))[0].detach())
                   for vz, s in zip(self.vertex_z, self.lens_surfaces)]
            self._edge = (key, Cylinder(R, min(rim), max(rim), self.position.detach(), self.axis.detach(), self.up))
        return self._edge[1]

    @property
    def vertex_t(self):
        """The vertices' z in the lens frame as tensors, summed from the thicknesses on each
        use (differentiable with respect to them; each trace builds its own graph)."""
        out = [torch.zeros((), dtype=self.position.dtype, device=self.position.device)]
        for t in self.thickness:
            out.append(out[-1] + t)
        return out

    def __repr__(self):
        return f"Lens({self.name!r}, {len(self.lens_surfaces)} surfaces, {[g.name for g in self.glasses]}, diameter={self.diameter:g})"

    def _check_no_crossing(self):
        """Consecutive surfaces may touch but never cross inside the diameter."""
        r = torch.linspace(0.0, self.diameter / 2, 1025, dtype=torch.float64)
        with torch.no_grad():
            z = [vz + s.to(torch.float64, "cpu").sag(r * r)[0] for vz, s in zip(self.vertex_z, self.lens_surfaces)]
        for j in range(len(z) - 1):
            gap = z[j + 1] - z[j]
            bad = gap < -1e-9 * (1.0 + self.diameter)
            if bool(bad.any()):
                at = float(r[bad.nonzero()[0, 0]])
                raise ValueError(f"{self.name}: thickness: surfaces[{j}] and surfaces[{j + 1}] cross inside the diameter "
                                 f"(at r = {at:.6g} the gap is {float(gap[bad][0]):.6g}; thickness[{j}] is too small)")

    # ---------------------------------------------------------------- the interface
    def register(self, media):
        self.media = [0] + [media.add(g) for g in self.glasses] + [0]

    def prepare(self, device):
        """The media ids as a tensor on `device` (`_interact_masked`), made before the bounces:
        a tensor made from host data inside a bounce would wait for the device."""
        self._media_tensor = torch.tensor(self.media, device=device)

    def materials(self):
        return list(self.glasses)

    def bounds(self):
        boxes = [s.bounds() for s in self.lens_surfaces] + [self.edge.bounds()]
        return torch.stack([b[0] for b in boxes]).amin(0), torch.stack([b[1] for b in boxes]).amax(0)

    def surfaces(self):
        return [(f"{self.name} surface {j}", s) for j, s in enumerate(self.lens_surfaces)] + [(f"{self.name} edge", self.edge)]

    @property
    def material(self):
        return self.glasses[0]

    def drawables(self, detail=None):
        """One closed solid per glass (a cemented doublet: two, sharing their interface),
        each the exact revolved profile of its two sag surfaces and the edge between them,
        creased at the rims, smooth elsewhere: `[(name, glass, Tessellation)]`.
        `detail`: segments around (default 256: the polygon's silhouette is within
        1 - cos(pi / 256) = 7.5e-5 of the diameter)."""
        from .surfaces import Tessellation

        segments = 256 if detail is None else int(detail)
        out = []
        frame = torch.stack((self.lens_surfaces[0].right, self.lens_surfaces[0].up, self.axis), 0).detach().double().cpu()
        origin = self.position.detach().double().cpu()
        for j, glass in enumerate(self.glasses):
            front, back = self.lens_surfaces[j], self.lens_surfaces[j + 1]
            pf, nf = front.profile()
            pb, nb = back.profile()
            pf = pf + torch.tensor([0.0, self.vertex_z[j]], dtype=torch.float64)
            pb = pb + torch.tensor([0.0, self.vertex_z[j + 1]], dtype=torch.float64)
            R = float(pf[-1, 0])
            edge = torch.tensor([[R, float(pb[-1, 1])], [R, float(pf[-1, 1])]], dtype=torch.float64)
            # back surface outward (faces +z), down the edge (faces +r), front surface inward (faces -z)
            profile = torch.cat((pb, edge, pf.flip(0)))
            normals = torch.cat((-nb, torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=torch.float64), nf.flip(0)))
            vertices, faces, vnormals = revolve(profile, normals, segments)
            out.append((f"{self.name}" + (f" {j + 1}" if len(self.glasses) > 1 else ""), glass,
                        Tessellation(origin + vertices @ frame, faces, vnormals @ frame)))
        return out

    def to(self, dtype=None, device=None):
        out = copy.copy(self)
        out.lens_surfaces = [s.to(dtype, device) for s in self.lens_surfaces]
        out._edge = None
        out.position = self.position.to(device=device, dtype=dtype)
        out.thickness = [t.to(device=device, dtype=dtype) for t in self.thickness]
        out.axis = self.axis.to(device=device, dtype=dtype)
        return out

    def _local(self, origin, direction):
        first = self.lens_surfaces[0]
        o, d = first.to_local(origin, direction)
        return o, d

    def _local_columns(self, origin, direction):
        """`_local` as columns: `((x, y, z), (L, M, N))`, contiguous `[m]` tensors (the
        second None without `direction`)."""
        first = self.lens_surfaces[0]
        if first.identity:  # (a column of the difference is the difference of the columns)
            return (tuple(origin[:, i] - first.position[i] for i in range(3)),
                    None if direction is None else tuple(direction[:, i].contiguous() for i in range(3)))
        o = first.to_local(origin)
        return kernels.columns(o), None if direction is None else kernels.columns(first.vector_to_local(direction))

    def _z_range(self):
        """(z_min, z_max) of the solid in the lens frame."""
        lo = min(vz + s._bracket_slab()[0] for vz, s in zip(self.vertex_z, self.lens_surfaces))
        hi = max(vz + s._bracket_slab()[1] for vz, s in zip(self.vertex_z, self.lens_surfaces))
        return lo, hi

    def intersect(self, rays, leaving=None):
        """The nearest hit on the surfaces and the edge. Rays that all start before the
        solid (z below its lowest point) can meet only the first surface or the edge first
        (to reach another surface inside the diameter they cross the first); rays all after
        it, only the last surface or the edge. Others are tested against everything.

        The hits of rays that all enter through the first surface (a conic) are found on
        columns (`_front_hits`); their record keeps those columns (`Hit.local`) for
        `interact`, which goes on from them."""
        N = len(self.lens_surfaces)
        z_lo, z_hi = self._z_range()
        leaves = leaving is not None and kernels.anyof(leaving >= 0)
        first = self.lens_surfaces[0]
        fast = not leaves and self._compiled(len(rays), rays.origin, rays.direction)
        if fast:
            got = compiled.front(self, z_lo, rays.origin, rays.direction)
            if got is not None:
                t, mask, front, index, point, normal, residual = got
                hit = Hit(t, point, normal, mask, front, index)
                hit.residual = residual
                return hit
        if not leaves and not fast and not first.aspheric_terms:
            oc, dc = self._local_columns(rays.origin, rays.direction)
            if kernels.allof(oc[2] < z_lo):
                lean = self._front_hits(oc, dc, z_lo)
                if lean is not None:
                    # The hits' columns in the lens frame, from the hit points (as `interact`
                    # would find them from the record: the same numbers either way).
                    t, mask = lean
                    point = rays.at(t)
                    (x, y, z), _ = self._local_columns(point, None)
                    normal = first.normal_columns(x, y, z)
                    hit = make_hit(rays, t, mask, first.to_world(torch.stack(normal, -1)), point=point)
                    hit.local = (x, y, z) + dc + normal
                    return hit
        o, d = self._local(rays.origin, rays.direction)
        candidates = range(N)
        if not leaves:
            if kernels.allof(o[:, 2] < z_lo):
                candidates = [0]
            elif kernels.allof(o[:, 2] > z_hi):
                candidates = [N - 1]
        best_t = best_j = None
        vt = self.vertex_t
        scale = kernels.inf_norm(rays.origin)
        for j in candidates:
            vz, s = vt[j], self.lens_surfaces[j]
            shifted = o if j == 0 else _shift(o, vz)
            t, ok = s.local_intersect(shifted, d, None if leaving is None else leaving == j, scale)
            if best_t is None:
                best_t = torch.where(ok, t, torch.full_like(t, float("inf")))
                best_j = torch.where(ok, j, torch.full_like(ok, -1, dtype=torch.long))
                continue
            closer = ok & (t < best_t)
            best_t, best_j = torch.where(closer, t, best_t), torch.where(closer, j, best_j)
        if not (candidates == [0] and self._clear_of_edge(o, d, z_lo, z_hi)):
            t, ok = self.edge.local_intersect(o, d, None if leaving is None else leaving == N)
            closer = ok & (t < best_t)
            if kernels.anyof(closer):
                best_t, best_j = torch.where(closer, t, best_t), torch.where(closer, N, best_j)
        mask = best_j >= 0
        t = torch.where(mask, best_t, torch.zeros_like(best_t))
        p = torch.addcmul(o, t.unsqueeze(-1), d)
        normal = self._local_normal(p, best_j)
        return make_hit(rays, t, mask, self.lens_surfaces[0].to_world(normal), best_j)

    def _compiled(self, m, *tensors):
        """Whether `m` rays (with these tensors of theirs) take the compiled path
        (`core.compiled`): `compiled.wanted` (enough rays, float64 on the CPU, nothing
        requiring grad)."""
        return compiled.wanted(m, *tensors, self.position, self.axis, *self.thickness,
                               *(v for s in self.lens_surfaces for v in (s.radius_of_curvature, s.conic, s.aspheric,
                                                                         s.position)))

    def _front_hits(self, o, d, z_lo):
        """Hits on the first surface (a conic) of rays that all start before the solid
        (below z_lo), from their local columns `o`, `d`: `(t, mask)` (t = 0 for a miss),
        or None where the general search is needed: a ray may meet the edge first, or
        meets the conic's sheet twice inside the aperture.

        A ray that meets the surface inside the aperture cannot meet the edge cylinder
        before: from where it is inside the cylinder (its start, or its crossing of the
        plane z_lo below every rim) to the hit, r^2 is convex along the line, and r <= R
        at both ends. A ray along -z (or across) from below z_lo never reaches the solid."""
        s = self.lens_surfaces[0]
        c, k = s.curvature, s.conic
        ck = c * (1.0 + k)
        x, y, z = o
        L, M, N = d
        t1, t2, real, _ = kernels.conic_roots(o, d, c, k)
        R2 = (self.diameter / 2) ** 2
        xa, ya, za = torch.addcmul(x, t1, L), torch.addcmul(y, t1, M), torch.addcmul(z, t1, N)
        ok1 = real & (t1 > 0) & (ck * za <= 1.0) & (torch.addcmul(xa * xa, ya, ya) <= R2)
        away = N <= 0
        if not kernels.allof((ok1 & (torch.addcmul(x * x, y, y) <= R2)) | away):
            ahead, inside = self._inside_edge_at(o, d, (z_lo,))
            if not kernels.allof((ok1 & inside) | ~ahead):
                return None
        # The other root, where it is on the conic's sheet through the vertex, in front.
        two = real & (t2 > 0) & (ck * torch.addcmul(z, t2, N) <= 1.0)
        if kernels.anyof(two):
            x2, y2 = torch.addcmul(x, t2, L), torch.addcmul(y, t2, M)
            ok2 = two & (torch.addcmul(x2 * x2, y2, y2) <= R2)
            if kernels.anyof(ok2 & (~ok1 | (t2 < t1))):
                return None
        return torch.where(ok1, t1, 0.0), ok1

    def _local_normal(self, p, j):
        """Unit normals (lens frame) at local points on surface j (the edge: outward)."""
        N = len(self.lens_surfaces)
        normal = None
        for k, (vz, s) in enumerate(zip(self.vertex_t, self.lens_surfaces)):
            here = j == k
            if kernels.allof(here):
                return s.local_normal(_shift(p, vz))
            if kernels.anyof(here):
                n_k = s.local_normal(_shift(p, vz))
                normal = n_k if normal is None else torch.where(here.unsqueeze(-1), n_k, normal)
        normal = torch.zeros_like(p) if normal is None else normal
        edge = j == N
        if kernels.anyof(edge):
            radial = torch.stack((p[:, 0], p[:, 1], torch.zeros_like(p[:, 0])), -1) / self.edge.radius
            normal = torch.where(edge.unsqueeze(-1), radial, normal)
        return normal

    def residual(self, points, index):
        out = None
        N = len(self.lens_surfaces)
        for j in range(N + 1):  # the surfaces, then the edge
            here = index == j
            if not kernels.anyof(here):
                continue
            surface = self.edge if j == N else self.lens_surfaces[j]
            if out is None and kernels.allof(here):  # all on one surface
                return surface.residual(points)
            out = torch.where(here, surface.residual(points), 0.0 if out is None else out)
        return torch.zeros(points.shape[0], dtype=points.dtype, device=points.device) if out is None else out

    def interact(self, bounce, rows, hit):
        """Edge hits are absorbed; a surface hit refracts from the ray's medium into the
        medium on the other side (forward: the gap after it). Rays entering through the
        first surface then go on through the others here, in order, while each next hit
        lies inside the aperture and no reflection turns them (see `_onward`)."""
        N = len(self.lens_surfaces)
        tracer = bounce.tracer
        if tracer.active is not None:
            self._interact_masked(bounce, rows, hit)
            return
        edge = hit.index == N
        if kernels.anyof(edge):
            bounce.stop(rows[edge], "absorbed")
            on = ~edge
            if not kernels.anyof(on):
                return
            rows, hit = rows[on], hit.select(on)
        j = hit.index
        forward = hit.front
        if (N > 1 and kernels.allof(forward & (j == 0))
                and kernels.allof(kernels.pick_rows(bounce.medium, rows) == self.media[0])):
            # The common case: every ray enters through the front from outside: the first
            # refraction too is done on columns, with the others (from the columns of the
            # hits, where the record keeps them).
            self._onward(bounce, rows, hit.point, kernels.pick_rows(bounce.direction, rows), refract_first=True,
                         local=hit.local, normal=hit.normal)
            return
        media = torch.tensor(self.media, device=j.device)
        into = torch.where(forward, media[j + 1], media[j])
        direction, reflected = refract_rows(bounce, rows, hit.normal, bounce.index(rows), bounce.index(rows, into))
        go = forward & ~reflected & (j == 0)
        onward = N > 1 and kernels.anyof(go)
        if onward and kernels.allof(go):  # the common case: every ray entered through the front
            self._onward(bounce, rows, hit.point, direction)
            return
        medium = torch.where(reflected, bounce.medium.index_select(0, rows), into)
        bounce.set(rows, direction=direction, medium=medium, leaving=j)
        if onward:
            self._onward(bounce, rows[go], hit.point[go], direction[go])

    def _interact_masked(self, bounce, rows, hit):
        """`interact` in the masked loop (`rows` all the rays, `bounce.tracer.active` those
        on this lens): edge hits absorbed, surface hits refracted into the medium on the
        other side, each bounce one surface (no sequential run through the lens, whose
        hand-backs would compact the rays)."""
        tracer = bounce.tracer
        active = tracer.active
        j = torch.where(active, hit.index, 0)  # (another element's index may be beyond this lens's)
        edge = j == len(self.lens_surfaces)
        tracer.active = active & edge
        bounce.stop(rows, "absorbed")
        tracer.active = active & ~edge
        j = torch.where(edge, 0, j)
        media = self._media_tensor
        into = torch.where(hit.front, media[j + 1], media[j])
        direction, reflected = refract_rows(bounce, rows, hit.normal, bounce.index(rows), bounce.index(rows, into))
        bounce.set(rows, direction=direction, medium=torch.where(reflected, bounce.medium, into), leaving=j)
        tracer.active = active

    def _onward(self, bounce, rows, point, direction, refract_first=False, local=None, normal=None):
        """Sequential tracing from surface 0 (rays just refracted forward into gap 1, their
        new state not yet written; with `refract_first`, rays on surface 0 still to refract
        into it, and `local`, where given, their columns in the lens frame with the normal's
        there, `Hit.local` of `intersect`, or `normal`, the world normals there, from the
        record: the compiled path, `_onward_compiled`, takes these).

        At each step the ray, on surface j inside the aperture, is checked not to meet
        surface j again, then meets surface j + 1: inside the aperture, the segment stays
        inside the edge cylinder (both ends are within it, and it is convex), so that hit
        is the nearest. A ray leaving surface j forward can meet it again only where the
        side it enters is the convex one (curvature > 0: the other root of its quadric is
        checked; an asphere is searched again). Rays that fail a check, reflect (total
        internal or Fresnel) or miss are handed back to the tracer in the state they
        reached. The work is done on column tensors (x, y, z apart), a few dozen
        elementwise operations per surface, and each ray's state is written once."""
        N = len(self.lens_surfaces)
        first = self.lens_surfaces[0]
        tracer = bounce.tracer
        if (refract_first and not tracer.fresnel and tracer.n_table.dtype == torch.float64
                and not (torch.is_grad_enabled() and tracer.n_table.requires_grad)
                and self._compiled(rows.numel(), point, direction)):
            self._onward_compiled(bounce, rows, point, direction, normal)
            return
        vt = self.vertex_t
        normal0 = None
        if local is not None:
            x, y, z, L, M, Nz = local[:6]
            normal0 = local[6:]
        else:
            (x, y, z), (L, M, Nz) = self._local_columns(point, direction)
        R2 = (self.diameter / 2) ** 2
        # Indices of refraction: numbers where every ray sees the same (no dispersion, or one
        # wavelength), else per ray from the trace's table.
        per_ray = tracer.per_ray_index()
        wl = tracer.wavelength_rows(rows) if per_ray else None

        def n_of(medium, wl):
            return tracer.n_table[medium].index_select(0, wl) if per_ray else tracer.n_scalar(medium)

        def hand_back(keep_mask, j):
            """Write the state of the rows not in `keep_mask` (on surface j, refracted into
            gap j + 1) and keep the others."""
            nonlocal rows, x, y, z, L, M, Nz, wl
            if keep_mask is None or kernels.allof(keep_mask):
                return
            out = (~keep_mask).nonzero().squeeze(1)
            self._write(bounce, rows.index_select(0, out), first, *(v.index_select(0, out) for v in (x, y, z, L, M, Nz)),
                        self.media[j + 1], j)
            keep = keep_mask.nonzero().squeeze(1)
            rows, x, y, z, L, M, Nz = (v.index_select(0, keep) for v in (rows, x, y, z, L, M, Nz))
            if wl is not None:
                wl = wl.index_select(0, keep)

        def refract(surface, xs, ys, zs, L, M, Nz, n1, n2, n=None):
            """Snell (and Fresnel) at `surface`, at the local columns of the hit relative to
            its vertex (or its normal's columns `n` there): the new direction's columns and
            the reflected mask."""
            n = surface.normal_columns(xs, ys, zs) if n is None else n
            out, tir, cos_i, cos_t = kernels.snell_columns((L, M, Nz), n, n1, n2)
            reflected = fresnel_choice(tracer, tir, cos_i, cos_t, n1, n2, rows)
            if reflected is not tir and kernels.anyof(reflected & ~tir):
                # Fresnel's reflections (total internal ones are mirrored already).
                two = 2.0 * torch.addcmul(torch.addcmul(L * n[0], M, n[1]), Nz, n[2])
                mirror = (L - two * n[0], M - two * n[1], Nz - two * n[2])
                out = tuple(torch.where(reflected & ~tir, a, b) for a, b in zip(mirror, out))
            return (*out, reflected, cos_t)

        cos_t = None  # |cos| of the angle between each ray and the normal where it last refracted
        if refract_first:
            s0 = self.lens_surfaces[0]
            L, M, Nz, reflected, cos_t = refract(s0, x, y, z, L, M, Nz, n_of(self.media[0], wl), n_of(self.media[1], wl),
                                                 normal0)
            if kernels.anyof(reflected):
                back = reflected.nonzero().squeeze(1)
                self._write(bounce, rows.index_select(0, back), first, *(v.index_select(0, back) for v in (x, y, z, L, M, Nz)),
                            self.media[0], 0)
                go = (~reflected).nonzero().squeeze(1)
                rows, x, y, z, L, M, Nz, cos_t = (v.index_select(0, go) for v in (rows, x, y, z, L, M, Nz, cos_t))
                if wl is not None:
                    wl = wl.index_select(0, go)
            if rows.numel() == 0:
                return

        for j in range(N):
            s = self.lens_surfaces[j]
            c, k = s.curvature, s.conic
            # 1. Not again on surface j.
            again = None
            if s.aspheric_terms:
                _, again = s.local_intersect(torch.stack((x, y, z - vt[j]), -1), torch.stack((L, M, Nz), -1),
                                             torch.ones_like(rows, dtype=torch.bool))
            elif float(c.detach()) > 0 and not (float(k.detach()) == 0 and self._chords_leave_cap(cos_t, float(c.detach()))):
                zz = z - vt[j]
                # The other root (the first is the start itself, ~0).
                _, t2, real, _ = kernels.conic_roots((x, y, zz), (L, M, Nz), c, k)
                xa, ya, za = torch.addcmul(x, t2, L), torch.addcmul(y, t2, M), torch.addcmul(zz, t2, Nz)
                again = real & (t2 > 0) & (c * (1.0 + k) * za <= 1.0) & (torch.addcmul(xa * xa, ya, ya) <= R2)
            if j == N - 1:
                hand_back(None if again is None else ~again, j)
                self._write(bounce, rows, first, x, y, z, L, M, Nz, self.media[N], j)
                self._certify_exit(bounce, rows, (x, y, z), (L, M, Nz))
                return
            hand_back(None if again is None else ~again, j)
            if rows.numel() == 0:
                return
            # 2. The next surface.
            nxt = self.lens_surfaces[j + 1]
            vz1 = vt[j + 1]
            zz = z - vz1
            if nxt.aspheric_terms:
                t, ok = nxt.local_intersect(torch.stack((x, y, zz), -1), torch.stack((L, M, Nz), -1))
            else:
                c, k = nxt.curvature, nxt.conic
                ck = c * (1.0 + k)
                # The root through the vertex sheet (checked below); the far one is never
                # met first from inside the lens.
                t, _, real, _ = kernels.conic_roots((x, y, zz), (L, M, Nz), c, k, far=False)
                ok = real & (t > 0)
            xn, yn, zn = torch.addcmul(x, t, L), torch.addcmul(y, t, M), torch.addcmul(zz, t, Nz)
            r2 = torch.addcmul(xn * xn, yn, yn)
            ok = ok & (r2 <= R2)
            ckz = None
            if not nxt.aspheric_terms:
                ckz = ck * zn
                ok = ok & (ckz <= 1.0)
            if not kernels.allof(ok):
                hand_back(ok, j)
                keep = ok.nonzero().squeeze(1)
                t, xn, yn, zn, r2 = (v.index_select(0, keep) for v in (t, xn, yn, zn, r2))
                ckz = None if ckz is None else ckz.index_select(0, keep)
            if rows.numel() == 0:
                return
            tracer.travel(bounce, rows, t, n_of(self.media[j + 1], wl), self.media[j + 1])
            start = None
            if tracer.keeps_paths:
                start = first.position + first.to_world(torch.stack((x, y, z), -1))
            # The residual of the hit.
            if nxt.aspheric_terms:
                tracer.note_residual(nxt.local_residual(torch.stack((xn, yn, zn), -1)))
            else:
                # |F| / 2 at the hit is its distance from the surface, to first order.
                tracer.note_residual(torch.addcmul(c * r2, ckz - 2.0, zn).abs().max() * 0.5)
            x, y, z = xn, yn, zn + vz1
            if start is not None:
                tracer.draw(rows, start, first.position + first.to_world(torch.stack((x, y, z), -1)))
            # 3. Refract at surface j + 1 into the gap after it (unit vectors, closed form).
            normal = None if ckz is None else nxt.normal_columns(xn, yn, zn, ckz=ckz)
            L2, M2, N2, reflected, cos_t = refract(nxt, xn, yn, zn, L, M, Nz, n_of(self.media[j + 1], wl), n_of(self.media[j + 2], wl),
                                                   normal)
            if kernels.anyof(reflected):
                # The reflected rays stay in gap j + 1, on surface j + 1: handed back.
                back = reflected.nonzero().squeeze(1)
                self._write(bounce, rows.index_select(0, back), first, *(v.index_select(0, back) for v in (x, y, z, L2, M2, N2)),
                            self.media[j + 1], j + 1)
                go = (~reflected).nonzero().squeeze(1)
                rows, x, y, z, L2, M2, N2, cos_t = (v.index_select(0, go) for v in (rows, x, y, z, L2, M2, N2, cos_t))
                if wl is not None:
                    wl = wl.index_select(0, go)
            L, M, Nz = L2, M2, N2
            if rows.numel() == 0:
                return

    def _onward_compiled(self, bounce, rows, point, direction, normal=None):
        """`_onward(refract_first=True)` by the compiled loop (`core.compiled.onward`) from
        the world hit points, directions and normals (found from the points where not
        given): the same steps per ray, then each ray's state written once, its travel
        through each gap (where the trace tracks it), the reflections counted."""
        tracer = bounce.tracer
        first = self.lens_surfaces[0]
        N = len(self.lens_surfaces)
        if normal is None:
            (x, y, z), _ = self._local_columns(point, None)
            normal = first.to_world(torch.stack(first.normal_columns(x, y, z), -1))
        per_ray = tracer.per_ray_index()
        if per_ray:
            wl = tracer.wavelength_rows(rows)
            index = torch.stack([tracer.n_table[medium].index_select(0, wl) for medium in self.media])
        else:
            index = torch.stack([tracer.n_scalar(medium) for medium in self.media]).reshape(-1, 1)
        again_from = []
        for s in self.lens_surfaces:
            c, k = float(s.curvature), float(s.conic)
            # (a sphere: `_chords_leave_cap` per ray; a conic: always checked)
            again_from.append(self._chord_bound(c) if c > 0 and k == 0 else math.inf)
        keep = tracer.keeps_paths
        out = compiled.onward(self, point, direction, normal, index, per_ray, again_from, self.vertex_z, keep)
        tracer.count("tir", out["tir"])
        if tracer.tracks_travel() or keep:
            start = point
            for j in range(N - 1):
                t = out["travel"][j]
                moved = (~torch.isnan(t)).nonzero().squeeze(1)
                if tracer.tracks_travel():
                    n = index[j + 1].index_select(0, moved) if per_ray else index[j + 1, 0]
                    tracer.travel(bounce, rows.index_select(0, moved), t.index_select(0, moved), n, self.media[j + 1])
                if keep:  # the segments from surface j to j + 1, in order
                    end = out["hits"][j]
                    tracer.draw(rows.index_select(0, moved), start.index_select(0, moved), end.index_select(0, moved))
                    start = end
        medium = self._media_tensor.index_select(0, out["gap"])  # (`prepare`'s media ids)
        bounce.set(rows, origin=out["origin"], direction=out["direction"], medium=medium, leaving=out["leave"])
        bounce.skip(rows, out["clear"])
        tracer.note_residual(out["residual"])

    def _chords_leave_cap(self, cos_t, c):
        """True when no ray just refracted into a spherical surface of curvature c > 0 (the
        cosines `cos_t` of its angles with the normal) can meet that surface again inside
        the aperture. A chord of a sphere leaving a point at angle theta to the inward
        normal spans a central angle of pi - 2 theta; the cap of the aperture spans
        alpha = asin(R c) on either side of the axis, so the chord's far end is beyond the
        cap wherever pi - 2 theta - alpha > alpha, that is cos(theta) > sin(alpha) (with a
        margin of 1e-6 for rounding)."""
        if cos_t is None or cos_t.numel() == 0:
            return cos_t is not None
        return float(cos_t.detach().min()) > self._chord_bound(c)

    def _chord_bound(self, c):
        """The cos(theta) above which a chord leaving a sphere of curvature c > 0 leaves
        the cap of the aperture (`_chords_leave_cap`)."""
        return (self.diameter / 2) * c + 1e-6

    def _write(self, bounce, rows, first, x, y, z, L, M, Nz, medium, leaving):
        """The state of `rows` after the lens: local columns to world points and directions."""
        if rows.numel() == 0:
            return
        point = first.position + first.to_world(torch.stack((x, y, z), -1))
        direction = first.to_world(torch.stack((L, M, Nz), -1))
        bounce.set(rows, origin=point, direction=direction, medium=torch.full_like(rows, medium),
                   leaving=torch.full_like(rows, leaving))

    def _certify_exit(self, bounce, rows, o, d):
        """Rays leaving the last surface forward (local columns `o`, `d`) that cannot meet
        this lens again on their way out: inside the edge cylinder until they pass the
        lens's last z (r^2 is convex along a line), and not again on the last surface
        (checked by the caller)."""
        if rows.numel() == 0:
            return
        ahead, inside = self._inside_edge_at(o, d, (self._z_range()[1],))
        clear = ahead & inside
        bounce.skip(rows if kernels.allof(clear) else rows[clear])

    def _clear_of_edge(self, o, d, z_lo, z_hi):
        """True when every ray (all starting before the solid) stays inside the edge
        cylinder over the solid's z range, or never gets there: r <= R at both ends of the
        range means r <= R between them."""
        ahead, inside = self._inside_edge_at(kernels.columns(o), kernels.columns(d), (z_lo, z_hi))
        return kernels.allof(inside | ~ahead)

    def _inside_edge_at(self, o, d, zs):
        """For rays (local columns `o`, `d`): whether they travel along +z, and whether,
        where they cross each plane z of `zs`, they are inside the edge cylinder."""
        x0, y0, z0 = o
        L, M, N = d
        ahead = N > 0
        inv = 1.0 / torch.where(ahead, N, 1.0)
        R2 = (self.diameter / 2) ** 2
        inside = None
        for z in zs:
            t = ((z - z0) * inv).clamp(min=0)
            x, y = torch.addcmul(x0, t, L), torch.addcmul(y0, t, M)
            at = torch.addcmul(x * x, y, y) <= R2
            inside = at if inside is None else inside & at
        return ahead, inside

def _shift(p, vz):
    """Points `[m, 3]` moved by -vz along z (vz a 0-d tensor: differentiable)."""
    return torch.stack((p[:, 0], p[:, 1], p[:, 2] - vz), -1)


def paraxial(lens, wavelength=D_LINE):
    """First-order properties of a lens element from a paraxial (y, nu) ray trace in
    float64 (Smith, Modern Optical Engineering, 4th ed., ch. 3), in air (index 1) on both
    sides: a dict with `efl` (effective focal length), `bfl` (back focal distance: last
    vertex to the rear focus), `ffl` (front focal distance: first vertex to the front
    focus, negative when the focus lies before it), `f_number` (efl / diameter) and the
    principal planes' distances from the first and last vertices, `front_principal` and
    `rear_principal`. Differentiable with respect to radii and thicknesses.
    """
    n = [1.0] + [float(g.index(torch.tensor(wavelength, dtype=torch.float64)) if g.dispersive else g.index())
                 for g in lens.glasses] + [1.0]
    c = [s.curvature.to(torch.float64) for s in lens.lens_surfaces]
    t = [x.to(torch.float64) for x in lens.thickness]

    def marginal(curvatures, indices, thicknesses):
        """The (y, nu) of a ray entering parallel at height 1, after the last surface."""
        y, nu = torch.ones((), dtype=torch.float64), torch.zeros((), dtype=torch.float64)
        for j, cj in enumerate(curvatures):
            nu = nu - y * cj * (indices[j + 1] - indices[j])
            if j < len(thicknesses):
                y = y + thicknesses[j] * nu / indices[j + 1]
        return y, nu

    y, nu = marginal(c, n, t)
    efl, bfl = -1.0 / nu, -y / nu
    # The front focus: the lens reversed (surfaces in reverse order, curvatures negated).
    yb, nub = marginal([-x for x in reversed(c)], n[::-1], t[::-1])
    ffl = yb / nub  # from the first vertex, along +axis (negative: in front of it)
    return {"efl": efl, "bfl": bfl, "ffl": ffl, "f_number": efl / lens.diameter,
            "rear_principal": bfl - efl, "front_principal": ffl + efl, "wavelength": wavelength}
