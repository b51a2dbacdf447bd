"""Caustic design: a glass slab whose height-field exit face makes a collimated beam draw a
target image on a receiver (issue 12, "a lens whose light draws a picture").

Geometry (all lengths in mm). A collimated beam of unit power travels along +z, filling
the `size` x `size` square of the slab's flat entry face (local z = -thickness, normal
incidence: no refraction there). The exit face is a `core.surfaces.heightfield.Heightfield`
(a C2 bicubic B-spline of `grid` x `grid` control heights over the same square, the top of
the slab; the lowest node of its control net, extended as the spline extends it, at
z = 0). The receiver is a `core.detector.Detector` at z = `distance`, normal +z, up +y,
`receiver` mm square (the lens's size by default), with the target's resolution; its
image's row 0 is the +y edge, columns run along +x, as the target's. Rays that the face
sends beyond the receiver are lost (counted in the trace's `escaped_rays`).

Method, in two stages (after Schwartzburg, Testuz, Tagliasacchi and Pauly, "High-contrast
computational caustic design", SIGGRAPH 2014: an optimal-transport map first, then a
refinement of the surface against the simulated light):

1. `transport_heights`: the optimal transport from the uniform beam to the target density
   (squared distance cost) by entropic optimal transport on grids, coarse to fine
   (`_sinkhorn`: Sinkhorn's iterations in the log domain with the separable kernel and eps
   scaling; about 50 s at 256 x 256 on two cores). The map T is the gradient of a convex
   potential (Brenier): T(x) = x - grad f(x), and the face is that potential itself. For
   small angles a ray leaving the face with slope grad h is turned by (n - 1) grad h, so
   the face must be h = -f / (distance (n - 1)). f is evaluated at every control node of
   the face as the soft c-transform of the target's dual (`transport_potential`), at a
   blur of TEMPER = 2 times Sinkhorn's last eps (at 1 the white of a flat target ripples on
   the transport's cell scale; at 3 the edges soften), so no map is interpolated and no
   curl is left to integrate away.
   Why the face is finer than the target (FACE_PER_PIXEL = 8 control heights per target
   pixel, 2048 x 2048 at 256 x 256): where the target's bright part is disconnected or
   not convex (a black silhouette on white), the map must jump, and f has a crease there,
   a jump of its slope over a width of about eps / |jump|, far below a cell. A C2 spline
   rounds a crease over about two control cells, and the light of that strip is swept
   across the black. On the horse's transport start, the black keeps 2.1 % of the white's
   level with one control height per pixel, 1.1 % with 2, 0.56 % with 4 and 0.30 % with
   8 (the first version's design, a map on the transport's 128 grid interpolated and
   integrated by a Poisson solve, kept 2.7 %).
2. Adam on a correction of the heights through the real refracting trace
   (`core.tracer.trace` with gradients, Snell's law at the exact spline normals, no
   small-angle assumption): a `refine` x `refine` grid (one per target pixel), added
   bilinearly to the face's start, so the creases stay and the steps' ray noise is spread
   over a pixel. At each step fresh stratified, jittered rays over the aperture; loss =
   the mean squared difference between the Gaussian-blurred simulated image and the
   blurred target, both in units of their mean pixel value, plus `smoothness` times the
   mean square of the correction's second differences scaled to the dimensionless map
   Jacobian distance (n - 1) h'' (so the weight does not depend on the size or the
   distance). Adam's step moves light by 0.02 of a pixel (a larger one spends its noise
   on the white: at 0.1 a 1024-grid horse went from SSIM 0.76 to 0.55 in 20 steps), and
   the design is the bias-corrected running average of the iterates.

`init="flat"` skips stage 1 (Adam from a flat face, which for most targets ends in a poor
local minimum: rays must move tens of pixels, far beyond where the image's gradient reaches).
"""
import math
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch

from .detector import Detector
from .elements import Element
from .materials import glass as glass_named
from .ray import Rays
from .scene import Scene, trace
from .surfaces.heightfield import Heightfield, extend

D_LINE = 587.5618  # nm, the helium d line: the design wavelength
FACE_PER_PIXEL = 8  # the default face: control heights per target pixel along a side ...
MAX_DEFAULT_GRID = 2048  # ... at most this many (module notes: the width of the face's creases)
LR_PIXELS = 0.02  # Adam's step from the transport start, in pixels of light moved on the receiver
FLAT_LR_PIXELS = 0.1  # the same from a flat face (light must move far: a larger step)
AVERAGE = 0.9  # the weight of the running average of the heights (about 10 steps)
TRANSPORT_RESOLUTION = 256  # the transport's finest grid (m x m source cells and target cells)
TEMPER = 2.0  # the potential's eps over Sinkhorn's last (module notes)
BLUR_SIGMA = 0.7  # pixels, the loss's Gaussian blur


@dataclass
class Design:
    """The result of `design`.

    heights: `[grid, grid]` control heights (mm, detached). surface: the `Heightfield`
    (a slab) built from them. scene: the scene (lens and receiver) to trace with
    `design_rays`. losses: the loss of every Adam step. image: `[H, W]` the receiver's
    image on an independent trace with fresh rays (power; sums to the detected power).
    initial_image: the same for the stage-1 (transport) heights. target: the target
    normalised to unit power. seconds: the total time; stats: the final trace's stats.
    """

    heights: torch.Tensor
    surface: Heightfield
    scene: Scene
    losses: list
    image: torch.Tensor
    initial_image: Optional[torch.Tensor]
    target: torch.Tensor
    seconds: float
    stats: dict = field(default_factory=dict)
    wavelength: float = D_LINE


def _target(target, dtype):
    t = torch.as_tensor(np.asarray(target.detach().cpu() if isinstance(target, torch.Tensor) else target), dtype=dtype)
    if t.ndim != 2 or t.shape[0] < 2 or t.shape[1] < 2:
        raise ValueError(f"target: expected an [H, W] image (H, W >= 2), got shape {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()) or bool((t < 0).any()):
        raise ValueError("target: expected finite values >= 0")
    total = float(t.sum())
    if not total > 0:
        raise ValueError("target: expected some positive value (the image is black)")
    return t / total


def design_rays(m, size, thickness, dtype=torch.float64, device="cpu", generator=None, wavelength=D_LINE):
    """About `m` rays of the beam (k x k with k = ceil(sqrt(m))), one jittered in each cell of
    a k x k grid over the `size` square (stratified sampling), starting 1 mm before the
    entry face (z = -thickness - 1), direction +z, each of power 1 / k^2 (the beam's power
    is 1), carrying `wavelength` (nm)."""
    k = max(int(math.ceil(math.sqrt(m))), 1)
    cells = torch.arange(k, dtype=dtype, device=device)
    # the jitter is drawn on the CPU (where the generator lives), then moved
    u = torch.rand((k, k), generator=generator, dtype=dtype).to(device)
    v = torch.rand((k, k), generator=generator, dtype=dtype).to(device)
    x = ((cells.view(1, k) + u) / k - 0.5) * size
    y = ((cells.view(k, 1) + v) / k - 0.5) * size
    n = k * k
    z = torch.full((n,), -thickness - 1.0, dtype=dtype, device=device)
    origin = torch.stack((x.reshape(-1), y.reshape(-1), z), 1)
    direction = torch.zeros((n, 3), dtype=dtype, device=device)
    direction[:, 2] = 1.0
    return Rays(origin, direction, wavelength=torch.full((n,), float(wavelength), dtype=dtype, device=device),
                power=torch.full((n,), 1.0 / n, dtype=dtype, device=device))


def _soft_min(potential, log_weight, cost_rows, cost_columns, eps):
    """-eps log sum_j exp(potential_j / eps + log_weight_j - c(i, j) / eps) for every point i of
    an m x m grid, j over the other m x m grid, the cost separable into rows and columns
    (c = cost_rows[i_r, j_r] + cost_columns[i_c, j_c]): two log-sum-exps over m^3 terms."""
    a = potential / eps + log_weight
    b = torch.logsumexp(a.unsqueeze(0) - (cost_columns / eps).unsqueeze(1), dim=2)  # [i_c, j_r]
    return -eps * torch.logsumexp(b.unsqueeze(0) - (cost_rows / eps).unsqueeze(1), dim=2)


def _grid_cost(size, receiver, m, nodes=None):
    """The m target cell centres along either axis (receiver columns along +x, rows down from
    +y) and the separable halves of the cost 0.5 |x - y|^2 against source points `nodes` (the
    m source cell centres by default): `(x, yx, cost_rows [n, m], cost_columns [n, m])`."""
    x = ((torch.arange(m, dtype=torch.float64) + 0.5) / m - 0.5) * size
    yx = x * (receiver / size)
    nodes = x if nodes is None else nodes
    return x, yx, 0.5 * (nodes.view(-1, 1) + yx.view(1, -1)) ** 2, 0.5 * (nodes.view(-1, 1) - yx.view(1, -1)) ** 2


def _sinkhorn(target, size, receiver, resolution, iterations=8, shrink=0.5):
    """Entropic optimal transport from the uniform beam over the `size` square to the density
    `target` `[H, W]` over the `receiver` square (row 0 the +y edge), squared distance cost:
    Sinkhorn's iterations in the log domain (Cuturi 2013) on m x m grids of both, where the
    cost is separable, so one iteration is two log-sum-exps over m^3 terms instead of m^4
    (the "convolutional" form of Solomon et al. 2015). Coarse to fine: from 32 x 32 up to
    `resolution` (the target averaged over cells), the potentials carried up bilinearly and
    eps halved `iterations` sweeps at a time (eps scaling, Schmitzer 2019) from (side / 2)^2
    down to a quarter of a finest cell squared. Returns `(g, log_nu, eps, m)`: the target's
    dual and log weights on its m x m grid and the last eps."""
    target = torch.as_tensor(target, dtype=torch.float64).cpu()
    H, W = target.shape
    finest = max(min(int(resolution), H, W), 2)
    scales = [finest]
    while scales[-1] > 32:
        scales.append(scales[-1] // 2)
    scales = scales[::-1]
    eps = (max(size, receiver) / 2) ** 2
    f = g = None
    for k, m in enumerate(scales):
        nu = torch.nn.functional.interpolate(target[None, None], size=(m, m), mode="area")[0, 0].clamp(min=0.0)
        nu = nu / nu.sum()
        log_nu = torch.where(nu > 0, torch.log(nu.clamp(min=1e-300)), torch.full_like(nu, -math.inf))
        log_mu = torch.full((m, m), -2.0 * math.log(m), dtype=torch.float64)
        _, _, cost_rows, cost_columns = _grid_cost(size, receiver, m)
        if f is None:
            f = torch.zeros((m, m), dtype=torch.float64)
            g = torch.zeros((m, m), dtype=torch.float64)
        else:
            f, g = (torch.nn.functional.interpolate(p[None, None], size=(m, m), mode="bilinear", align_corners=False)[0, 0]
                    for p in (f, g))
        last = (receiver / m) ** 2 / (4.0 if k == len(scales) - 1 else 1.0)
        while True:
            for _ in range(iterations):
                f = _soft_min(g, log_nu, cost_rows, cost_columns, eps)
                g = _soft_min(f, log_mu, cost_rows.T, cost_columns.T, eps)
            if eps <= last:
                break
            eps = max(eps * shrink, last)
    return g, log_nu, eps, scales[-1]


def transport_map(target, size, receiver=None, resolution=TRANSPORT_RESOLUTION, iterations=8, shrink=0.5):
    """The optimal transport map (squared distance cost) from the uniform beam over the `size`
    square to the density `target` `[H, W]` over the `receiver` square (row 0 the +y edge),
    by `_sinkhorn` at `resolution`: the plan's barycentre, T(x_i) = sum_j pi_ij y_j / mu_i,
    a gradient map (Brenier) up to the blur. Returns `(x, tx, ty)`: the m source cell
    centres along either axis (mm, rising; row r of the source grid lies at y = x[r]) and
    the map's receiver coordinates `[m, m]` (mm) of every source cell."""
    receiver = size if receiver is None else receiver
    g, log_nu, eps, m = _sinkhorn(target, size, receiver, resolution, iterations, shrink)
    x, yx, cost_rows, cost_columns = _grid_cost(size, receiver, m)
    f = _soft_min(g, log_nu, cost_rows, cost_columns, eps)  # the source's dual, consistent with g
    a = g / eps + log_nu

    def moment(row_weight, column_weight):  # sum_j pi_ij w_j / mu_i for positive separable weights w
        b = a + torch.log(row_weight).view(-1, 1) + torch.log(column_weight).view(1, -1)
        b = torch.logsumexp(b.unsqueeze(0) - (cost_columns / eps).unsqueeze(1), dim=2)
        return torch.exp(torch.logsumexp(b.unsqueeze(0) - (cost_rows / eps).unsqueeze(1), dim=2) + f / eps)

    one = torch.ones(m, dtype=torch.float64)
    mass = moment(one, one)
    tx = moment(one, yx + receiver) / mass - receiver  # shifted to positive weights and back
    ty = moment(-yx + receiver, one) / mass - receiver
    return x, tx, ty


def transport_potential(target, size, grid, receiver=None, resolution=TRANSPORT_RESOLUTION, temper=TEMPER):
    """The transport's potential f `[grid, grid]` (mm^2) at the face's control nodes (node i
    at -size/2 + i size / (grid - 1) along x, row r at that y): the soft c-transform of
    `_sinkhorn`'s target dual g, f(x) = -e log sum_j nu_j exp((g_j - |x - y_j|^2 / 2) / e),
    at e = `temper` times Sinkhorn's last eps. Its gradient is x - T(x) for the map T of
    the plan at e: the beam's light moves by -grad f. Evaluated on any grid it is smooth
    where the target is and creased where the map must jump (the transition is about
    e / |jump| wide: far below a cell), which a map sampled on the transport's own grid and
    interpolated is not (module notes)."""
    receiver = size if receiver is None else receiver
    g, log_nu, eps, m = _sinkhorn(target, size, receiver, resolution)
    e = eps * float(temper)
    nodes = torch.linspace(-size / 2, size / 2, int(grid), dtype=torch.float64)
    _, _, cost_rows, cost_columns = _grid_cost(size, receiver, m, nodes)
    b = torch.logsumexp((g / e + log_nu).unsqueeze(0) - (cost_columns / e).unsqueeze(1), dim=2)  # [node column, j_r]
    f = torch.empty((len(nodes), len(nodes)), dtype=torch.float64)
    rows = max(1, (1 << 24) // (len(nodes) * m))  # about 128 MB of terms at a time
    for r in range(0, len(nodes), rows):
        f[r:r + rows] = -e * torch.logsumexp(b.unsqueeze(0) - (cost_rows[r:r + rows] / e).unsqueeze(1), dim=2)
    return f


def transport_heights(target, size, distance, grid, index, receiver=None, resolution=TRANSPORT_RESOLUTION,
                      temper=TEMPER):
    """Stage 1 (module notes): control heights `[grid, grid]` (float64) of an exit face that
    sends the uniform beam over the `size` square to the target's density (`target` `[H, W]`)
    on a `receiver` square (default `size`) `distance` beyond, for glass of index `index`, in
    the small-angle approximation: a ray leaving a face of slope grad h is turned by
    (n - 1) grad h, so the face that moves light by -grad f (`transport_potential`) is
    h = -f / (distance (n - 1)). The heights are shifted so that the extended control net's
    lowest node is at 0."""
    f = transport_potential(target, size, grid, receiver, resolution, temper)
    h = -f / (distance * (index - 1.0))
    return h - extend(h).min()


def _gaussian_blur(image, sigma=BLUR_SIGMA):
    """A separable Gaussian blur of `[H, W]` (radius 3 sigma, zero outside), differentiable."""
    if sigma <= 0:
        return image
    r = max(int(math.ceil(3 * sigma)), 1)
    x = torch.arange(-r, r + 1, dtype=image.dtype, device=image.device)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()
    im = image.unsqueeze(0).unsqueeze(0)
    im = torch.nn.functional.conv2d(im, k.view(1, 1, 1, -1), padding=(0, r))
    im = torch.nn.functional.conv2d(im, k.view(1, 1, -1, 1), padding=(r, 0))
    return im[0, 0]


def make_scene(heights, size, distance, thickness, material, resolution, receiver=None):
    """The lens (`Element('caustic', Heightfield slab, 'refract', material)`) and the receiver
    (`Detector` at z = distance, normal +z, `receiver` square, `resolution = (W, H)`)."""
    receiver = size if receiver is None else receiver
    surface = Heightfield(heights, float(size), thickness=float(thickness))
    detector = Detector((0.0, 0.0, float(distance)), (0.0, 0.0, 1.0), (float(receiver), float(receiver)), resolution)
    return surface, Scene([], [Element("caustic", surface, "refract", material)], detector=detector)


class Designer:
    """A caustic design that runs one Adam step at a time (`design` runs it to the end; the
    add-on steps it from a modal operator so Blender stays responsive). Arguments as `design`.

    `steps`: the planned number of steps (for the step's cosine decay; None: no decay).
    After construction the transport start is done (`initial_heights`, `[grid, grid]`).
    Adam moves a correction `delta` `[refine, refine]` (zero at the start), added to the
    start bilinearly on the face's grid (`face(delta)`). `step()` runs one Adam step and
    returns its loss; `image` is that step's simulated image (power, detached) and `losses`
    every step's loss; `averaged` the running average of the corrections (bias-corrected:
    the first step's correction has the whole weight at first). `finish(final_rays)`
    traces the face of the averaged correction once more with fresh rays and returns the
    `Design`.
    """

    def __init__(self, target, size=50.0, distance=300.0, grid=None, glass="N-BK7", thickness=5.0, rays=1_000_000,
                 lr=None, smoothness=1e-4, seed=0, init="transport", dtype=torch.float64, receiver=None,
                 blur=BLUR_SIGMA, wavelength=D_LINE, device="cpu", initial_rays=None, steps=None, average=AVERAGE,
                 step_pixels=None, refine=None):
        self.clock = time.perf_counter()
        if init not in ("transport", "flat"):
            raise ValueError(f"init: expected 'transport' or 'flat', got {init!r}")
        if grid is None:
            grid = default_grid(np.shape(target))
        if isinstance(grid, bool) or not isinstance(grid, int) or grid < 4:
            raise ValueError(f"grid: expected an integer >= 4, got {grid!r}")
        if refine is None:
            refine = min(grid, max(int(max(np.shape(target))), 4))
        if isinstance(refine, bool) or not isinstance(refine, int) or not 4 <= refine <= grid:
            raise ValueError(f"refine: expected an integer from 4 to grid ({grid}), got {refine!r}")
        for name, value in (("size", size), ("distance", distance), ("thickness", thickness)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ValueError(f"{name}: expected a number > 0, got {value!r}")
        if isinstance(rays, bool) or not isinstance(rays, int) or rays < 1:
            raise ValueError(f"rays: expected an integer >= 1, got {rays!r}")
        self.material = glass_named(glass) if isinstance(glass, str) else glass
        self.index = float(self.material.index(wavelength)) if hasattr(self.material, "index") else float(self.material)
        self.target = _target(target, dtype).to(device)
        self.size, self.distance, self.thickness = float(size), float(distance), float(thickness)
        self.receiver = float(size if receiver is None else receiver)
        self.rays, self.dtype, self.device, self.wavelength, self.blur = rays, dtype, device, wavelength, blur
        self.smoothness, self.grid, self.refine = smoothness, grid, refine
        H, W = self.target.shape
        self.resolution = (W, H)
        self.generator = torch.Generator().manual_seed(int(seed))
        if init == "transport":
            h0 = transport_heights(self.target.cpu(), self.size, self.distance, grid, self.index, self.receiver)
        else:
            h0 = torch.zeros((grid, grid), dtype=torch.float64)
        self.initial_heights = h0.to(dtype=dtype, device=device)
        self.delta = torch.zeros((refine, refine), dtype=dtype, device=device, requires_grad=True)
        spacing = self.size / (refine - 1)
        self.curvature_scale = self.distance * (self.index - 1.0) / spacing ** 2
        self.scale = H * W  # images in units of their mean pixel value (unit power over H W pixels)
        self.goal = _gaussian_blur(self.target, blur) * self.scale
        self.initial_image = None
        if init == "transport":
            self.initial_image = self.trace(self.initial_heights, initial_rays or rays).image
        # the step of the correction that moves light by one pixel on the receiver (small angles)
        self.pixel_lr = (self.receiver / max(H, W)) * spacing / (self.distance * (self.index - 1.0))
        if lr is None:  # a step that moves light by `step_pixels` pixels on the receiver
            lr = (step_pixels or (LR_PIXELS if init == "transport" else FLAT_LR_PIXELS)) * self.pixel_lr
        self.lr, self.steps, self.average = float(lr), steps, average
        self.optimizer = torch.optim.Adam([self.delta], lr=self.lr)
        self.averaged = self.delta.detach().clone()
        self.losses = []
        self.image = self.initial_image

    def face(self, delta):
        """The face's control heights `[grid, grid]`: the start plus the correction `delta`
        (bilinear between the correction's nodes; both grids span the same square),
        shifted so that the lowest node of the extended net is at z = 0 (the slab stays
        closed). Differentiable with respect to `delta`."""
        if delta.shape[0] != self.grid:
            delta = torch.nn.functional.interpolate(delta[None, None], size=(self.grid, self.grid), mode="bilinear",
                                                    align_corners=True)[0, 0]
        heights = self.initial_heights + delta
        return heights - extend(heights.detach()).min()

    @property
    def heights(self):
        """The face of the current correction (detached)."""
        return self.face(self.delta.detach())

    def trace(self, heights, rays, scene=None):
        """An independent trace (no gradients) of `heights` (or their `scene`, made by
        `make_scene`) with `rays` fresh rays: the `Result`."""
        with torch.no_grad():
            if scene is None:
                _, scene = make_scene(heights.detach(), self.size, self.distance, self.thickness, self.material,
                                      self.resolution, self.receiver)
            return trace(scene, rays=design_rays(rays, self.size, self.thickness, self.dtype, self.device,
                                                 self.generator, self.wavelength), dtype=self.dtype)

    def step(self):
        """One Adam step on fresh jittered rays; returns its loss."""
        delta = self.delta
        if self.steps:  # cosine decay to a tenth over the planned steps: the last steps average the ray noise out
            done = min(len(self.losses) / max(self.steps - 1, 1), 1.0)
            for group in self.optimizer.param_groups:
                group["lr"] = self.lr * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * done)))
        self.optimizer.zero_grad(set_to_none=True)
        _, scene = make_scene(self.face(delta), self.size, self.distance, self.thickness, self.material,
                              self.resolution, self.receiver)
        batch = design_rays(self.rays, self.size, self.thickness, self.dtype, self.device, self.generator,
                            self.wavelength)
        image = trace(scene, rays=batch, dtype=self.dtype).image
        data = ((_gaussian_blur(image, self.blur) * self.scale - self.goal) ** 2).mean()
        d2x = delta[:, 2:] - 2 * delta[:, 1:-1] + delta[:, :-2]
        d2y = delta[2:] - 2 * delta[1:-1] + delta[:-2]
        smooth = ((d2x * self.curvature_scale) ** 2).mean() + ((d2y * self.curvature_scale) ** 2).mean()
        loss = data + self.smoothness * smooth
        loss.backward()
        self.optimizer.step()
        with torch.no_grad():
            # the design is the running average of the iterates (Polyak-Ruppert, exponential,
            # bias-corrected as Adam's moments are: the start does not linger in it)
            k = len(self.losses) + 1
            self.averaged.add_(delta - self.averaged, alpha=(1.0 - self.average) / (1.0 - self.average ** k))
        self.image = image.detach()
        self.losses.append(float(loss.detach()))
        return self.losses[-1]

    def finish(self, final_rays=None):
        """The `Design` of the averaged correction, its image an independent trace with
        `final_rays` (default: the rays per step) fresh rays."""
        final = self.face(self.averaged if self.losses else self.delta.detach()).detach().clone()
        surface, scene = make_scene(final, self.size, self.distance, self.thickness, self.material, self.resolution,
                                    self.receiver)
        result = self.trace(final, final_rays or self.rays, scene)
        return Design(final, surface, scene, list(self.losses), result.image, self.initial_image, self.target,
                      time.perf_counter() - self.clock, result.stats, self.wavelength)


def default_grid(shape):
    """Control heights per side of the face for a target of `shape` `[H, W]`: FACE_PER_PIXEL
    per pixel of the longer side, at least 8 and at most MAX_DEFAULT_GRID (module notes)."""
    return int(min(max(FACE_PER_PIXEL * max(shape), 8), MAX_DEFAULT_GRID))


def design(target, size=50.0, distance=300.0, grid=None, glass="N-BK7", thickness=5.0, rays=1_000_000, steps=24,
           lr=None, smoothness=1e-4, seed=0, init="transport", progress=None, dtype=torch.float64, receiver=None,
           blur=BLUR_SIGMA, wavelength=D_LINE, final_rays=None, device="cpu", refine=None, step_pixels=None):
    """Design a caustic slab whose exit face draws `target` (module notes for geometry and method).

    target: `[H, W]` luminance >= 0 (tensor or array; row 0 the +y edge), normalised to the
    beam's unit power. size: the lens's (and beam's) square side, mm. distance: exit face
    to receiver, mm. grid: control heights per side of the face (default `default_grid`:
    8 per target pixel, at most 2048). refine: control heights per side of Adam's
    correction (default: one per target pixel, at most `grid`). glass: a glass name
    (core.materials) or a material. thickness: the slab's thinnest, mm (the entry face lies
    `thickness` below the lowest control height, which is kept at z = 0). rays: rays per
    step (stratified, jittered, fresh each step). steps: Adam steps (0: stage 1 only).
    lr: Adam's step (mm; default: the step that moves light by `step_pixels` of a receiver
    pixel in the small-angle approximation: 0.02 from the transport start, 0.1 from a flat
    face), decayed by a cosine to a tenth over the `steps`; the design is the running
    average of the iterates (weight `average` = 0.9 on the past). smoothness: weight of
    the correction's curvature term. seed: the random seed. init: "transport" (stage 1) or
    "flat". progress(step, steps, loss): called after each step. dtype: the trace's dtype.
    receiver: the receiver's side (default `size`). blur: the loss's Gaussian sigma in
    pixels. wavelength: the design wavelength, nm. final_rays: rays of the independent
    final trace (default `rays`). device: where the traces run (stage 1 runs on the CPU).
    Returns a `Design`. `Designer` is the same, one step at a time.
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ValueError(f"steps: expected an integer >= 0, got {steps!r}")
    designer = Designer(target, size, distance, grid, glass, thickness, rays, lr, smoothness, seed, init, dtype,
                        receiver, blur, wavelength, device, initial_rays=final_rays, steps=steps,
                        step_pixels=step_pixels, refine=refine)
    for step in range(steps):
        loss = designer.step()
        if progress is not None:
            progress(step + 1, steps, loss)
    return designer.finish(final_rays)


def image_figures(image, target):
    """Figures of merit of a caustic `image` against `target` (both `[H, W]`, any scale):
    a global SSIM-like score (one window over the whole image, constants of Wang et al.
    2004 for images scaled to peak 1), the correlation, and the power centroids (column, row)."""
    a = image.detach().to(torch.float64)
    b = target.detach().to(torch.float64)
    a, b = a / a.sum(), b / b.sum()
    peak = float(torch.maximum(a.max(), b.max()))
    a, b = a / peak, b / peak
    ma, mb = a.mean(), b.mean()
    va, vb = a.var(unbiased=False), b.var(unbiased=False)
    cov = ((a - ma) * (b - mb)).mean()
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    ssim = ((2 * ma * mb + c1) * (2 * cov + c2)) / ((ma ** 2 + mb ** 2 + c1) * (va + vb + c2))
    H, W = a.shape
    rows = torch.arange(H, dtype=torch.float64).view(-1, 1)
    cols = torch.arange(W, dtype=torch.float64).view(1, -1)

    def centroid(x):
        return float((x * cols).sum() / x.sum()), float((x * rows).sum() / x.sum())

    return {"ssim": float(ssim), "correlation": float(cov / (va.sqrt() * vb.sqrt())),
            "centroid": centroid(a), "target_centroid": centroid(b)}
