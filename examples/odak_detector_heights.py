"""Odak's mirror-heights example (its test/test_learn_raytracing_detector.py), ported by
changing its imports: a 20 x 20 `planar_mesh` mirror above a 100 x 100 `detector`, its
heights optimized by AdamW so that the 40 x 40 rays it reflects land on a target image.

    python examples/odak_detector_heights.py [--steps 10] [--target image.png] [--out DIR]
    /tmp/odak-venv/bin/python examples/odak_detector_heights.py --odak    # the same, with odak 0.2.7

The only line that differs between the two runs is the import: `from core import
raytracing, tools` here, `from odak.learn import raytracing, tools` with `--odak`. Odak's
test loads its own picture (test/data/kaan.png); without `--target` this script draws a
ring (`target.png` in `--out`) and loads it with `tools.load_image` as Odak's test loads
its picture. The loss is the example's: each ray gives a narrow Gaussian around the
pixel nearest its landing point (from the detector's distance image), the sum over rays
is scaled to a peak of 1 and compared with the target by a summed squared error. It
prints the loss at every step, the time, and writes the detector image, the heights
(`heights.pt`) and the mirror (`heights.ply`).
"""
import argparse
import math
import os
import sys
import time

import torch

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--odak", action="store_true", help="run with odak.learn instead of core")
parser.add_argument("--steps", type=int, default=10)
parser.add_argument("--target", default=None, help="a 100 x 100 RGB image (its green channel is the target)")
parser.add_argument("--out", default=None, help="output folder (default: out/odak_detector_heights[_odak])")
args = parser.parse_args()

if args.odak:
    import logging

    from odak.learn import raytracing, tools
    logging.disable(logging.CRITICAL)
else:
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from core import raytracing, tools

out = args.out or os.path.join("out", "odak_detector_heights" + ("_odak" if args.odak else ""))
os.makedirs(out, exist_ok=True)
torch.manual_seed(0)
device = torch.device("cpu")
detector_size = torch.tensor([0.1, 0.1], device=device)
detector_resolution = torch.tensor([100, 100], device=device)
detector_center = torch.tensor([0.0, 0.0, 0.0], device=device)
detector_tilt = torch.tensor([0.0, 0.0, 0.0], device=device)
mesh_size = torch.tensor([0.1, 0.1], device=device)
mesh_no = torch.tensor([20, 20], device=device)
mesh_center = torch.tensor([0.0, 0.0, 0.1], device=device)
ray_no = torch.tensor([40, 40], device=device)
learning_rate = 4e-5
mu = 1e-6

target_file = args.target
if target_file is None:  # a ring, in the green channel of an RGB picture
    target_file = os.path.abspath(os.path.join(out, "target.png"))
    y, x = torch.meshgrid(torch.linspace(-1, 1, 100), torch.linspace(-1, 1, 100), indexing="ij")
    ring = ((x ** 2 + y ** 2).sqrt() - 0.55).abs() < 0.12
    picture = torch.zeros(100, 100, 3)
    picture[..., 1] = ring * 255.0
    tools.save_image(target_file, picture, cmin=0.0, cmax=255.0)

detector = raytracing.detector(colors=1, center=detector_center, tilt=detector_tilt, size=detector_size,
                               resolution=detector_resolution, device=device)
mesh = raytracing.planar_mesh(size=mesh_size, number_of_meshes=mesh_no, offset=mesh_center, device=device, heights=None)
start_points, _, _, _ = tools.grid_sample(no=ray_no, size=[0.095, 0.095], center=[0.0, 0.0, 0.0])
end_points, _, _, _ = tools.grid_sample(no=ray_no, size=[0.095, 0.095], center=[0.0, 0.0, 0.1])
rays = raytracing.create_ray_from_two_points(start_points.to(device), end_points.to(device))
target = tools.load_image(target_file, normalizeby=255.0, torch_style=True)[1].unsqueeze(0).to(device)
optimizer = torch.optim.AdamW([mesh.heights], lr=learning_rate)
loss_function = torch.nn.MSELoss(reduction="sum")

losses = []
started = time.perf_counter()
for step in range(args.steps):
    optimizer.zero_grad()
    detector.clear()
    reflected_rays, _ = mesh.mirror(rays)
    points, values, distance_image = detector.intersect(reflected_rays)
    distance_min = torch.min(distance_image, dim=1).values.unsqueeze(-1)
    target_locations = torch.sum(1.0 / mu / math.sqrt(2 * math.pi)
                                 * torch.exp(-((distance_image - distance_min) ** 2) / 2.0 / mu ** 2), dim=0)
    target_locations = target_locations.reshape(1, 100, 100) / target_locations.max()
    loss = loss_function(target_locations, target)
    image = detector.get_image()
    loss.backward(retain_graph=True)
    optimizer.step()
    losses.append(loss.item())
    print(f"step {step}: loss {loss.item():.4f}", flush=True)
elapsed = time.perf_counter() - started

image = image.detach()
tools.save_image(os.path.join(out, "image.png"), image[0], cmin=0.0, cmax=float(image.max()) or 1.0)
tools.save_image(os.path.join(out, "targets.png"), target_locations.detach()[0], cmin=0.0, cmax=1.0)
mesh.save_heights(filename=os.path.join(out, "heights.pt"))
mesh.save_heights_as_PLY(filename=os.path.join(out, "heights.ply"))
print(f"{'odak' if args.odak else 'core'}: {args.steps} steps in {elapsed:.2f} s ({elapsed / max(args.steps, 1):.3f} s a step), "
      f"loss {losses[0]:.4f} -> {losses[-1]:.4f}")
