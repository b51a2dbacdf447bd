"""Benchmark rows of the wave-optics side (`python -m odak_blender bench`, "Rays with phase"):

- the Huygens (Rayleigh-Sommerfeld) sum, `core.wave.huygens`: samples x pixels per second,
  and its worst error against a NumPy longdouble sum of the same terms;
- the angular-spectrum propagator, `core.wave.angular_spectrum`: grid, time, and the energy
  error of an all-pass propagation (Parseval: no padding, no band limit) and of the padded,
  band-limited one of a field well inside the grid;
- the phase of coherent rays after long paths, float32 against float64: a tilted plane
  wave traced to a detector N wavelengths away, the field's phase against the exact one
  (longdouble).
Times are the best of a few runs in this process (`bench.best_time`).
"""
import math

import numpy as np
import torch

from core import wave
from core.detector import Detector
from core.scene import Scene
from core.sources import CollimatedSource
from core.tracer import trace

from .bench import best_time


def huygens_rows(quick=False):
    rows = []
    lam = 632.8  # nm
    k = 2 * np.pi / np.longdouble(lam * 1e-6)
    sizes = [(2000, 4096)] if quick else [(2000, 4096), (20000, 16384)]
    for sources, pixels in sizes:
        g = torch.Generator().manual_seed(3)
        q = torch.rand(sources, 3, generator=g, dtype=torch.float64) * torch.tensor([1.0, 1.0, 0.0]) - 0.5
        p = torch.rand(pixels, 3, generator=g, dtype=torch.float64) * torch.tensor([20.0, 2.0, 0.0]) + torch.tensor([-10.0, -1.0, 1000.0])
        a = torch.complex(torch.rand(sources, generator=g, dtype=torch.float64), torch.zeros(sources, dtype=torch.float64))
        normal = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        for dtype in (torch.float64, torch.float32):
            qd, pd = q.to(dtype), p.to(dtype)
            ad = a.to(torch.complex128 if dtype == torch.float64 else torch.complex64)
            out = {}

            def run():
                out["u"] = wave.huygens(qd, ad, pd, lam, normal.to(dtype))

            seconds = best_time(run, repeats=2 if quick else 3)
            # the reference: the same terms in longdouble for a few pixels
            pick = np.linspace(0, pixels - 1, 16).astype(int)
            Q, P = qd.double().numpy().astype(np.longdouble), pd.double().numpy()[pick].astype(np.longdouble)
            A = a.real.numpy().astype(np.longdouble)
            d = P[:, None, :] - Q[None, :, :]
            r = np.sqrt((d * d).sum(-1))
            cos = d[..., 2] / r
            phase = np.mod(k * r, 2 * np.pi)
            c = cos / (2 * np.pi * r)
            re = (c / r * np.cos(phase) + c * k * np.sin(phase)) @ A
            im = (c / r * np.sin(phase) - c * k * np.cos(phase)) @ A
            ref = re + 1j * im
            got = out["u"].detach().cpu().numpy()[pick].astype(np.clongdouble)
            error = float(np.max(np.abs(got - ref)) / np.max(np.abs(ref)))
            rows.append(dict(method="Huygens sum (Rayleigh-Sommerfeld I)", dtype=str(dtype).replace("torch.", ""),
                             size=f"{sources:,} samples x {pixels:,} pixels", time_s=seconds,
                             rate=f"{sources * pixels / seconds:.3g} terms/s", worst_error=error,
                             note="max abs(U - U_ref) / max abs(U_ref) over 16 pixels, L = 1000 mm"))
    return rows


def angular_spectrum_rows(quick=False):
    rows = []
    lam = 632.8
    for n in ([256, 1024] if quick else [256, 1024, 2048]):
        pitch = 2e-3  # mm
        x = (torch.arange(n, dtype=torch.float64) - n / 2) * pitch
        X, Y = torch.meshgrid(x, x, indexing="xy")
        w0 = n * pitch / 10
        field = torch.exp(-(X ** 2 + Y ** 2) / w0 ** 2).to(torch.complex128)
        # a random band-limited field for Parseval
        g = torch.Generator().manual_seed(n)
        noise = torch.complex(torch.randn(n, n, generator=g, dtype=torch.float64), torch.randn(n, n, generator=g, dtype=torch.float64))
        for label, f, kwargs in (("all-pass (no pad, no band limit)", noise, dict(pad=False, band_limit=False, check=False)),
                                 ("padded, band-limited", field, dict())):
            out = {}
            distance = 20.0

            def run():
                out["u"] = wave.angular_spectrum(f, pitch, distance, lam, **kwargs)

            seconds = best_time(run, repeats=2 if quick else 3)
            e0 = float((f.abs() ** 2).sum())
            e1 = float((out["u"].abs() ** 2).sum())
            if label.startswith("all-pass"):
                # propagating components only: the evanescent ones are dropped by design
                spectrum = torch.fft.fft2(f)
                fx = torch.fft.fftfreq(n, d=pitch, dtype=torch.float64)
                FX, FY = torch.meshgrid(fx, fx, indexing="xy")
                lam_mm = lam * 1e-6
                keep = (lam_mm * FX) ** 2 + (lam_mm * FY) ** 2 < 1
                e0 = float((spectrum.abs() ** 2 * keep).sum()) / (n * n)
            rows.append(dict(method=f"angular spectrum, {label}", dtype="complex128", size=f"{n} x {n}", time_s=seconds,
                             rate=f"{n * n / seconds:.3g} px/s", worst_error=abs(e1 - e0) / e0,
                             note=f"abs(energy out - energy in) / energy in, z = {distance:g} mm, pitch {pitch * 1e3:g} um"))
    return rows


def phase_rows(quick=False):
    """A tilted plane wave traced to a detector N wavelengths away: the worst phase error of
    its field at the pixels against the exact phase (longdouble)."""
    rows = []
    lam = 632.8
    theta = math.radians(1.0)
    for waves in (1e3, 1e6):
        L = waves * lam * 1e-6  # mm
        for dtype in (torch.float32, torch.float64):
            source = CollimatedSource([0.0, 0.0, 0.0], [math.sin(theta), 0.0, math.cos(theta)], size=[1.0, 1.0],
                                      rays=40000, wavelength=lam)
            detector = Detector([L * math.tan(theta), 0.0, L], [0.0, 0.0, -1.0], [0.5, 0.5], [8, 8], field="binning",
                                up=[0.0, 1.0, 0.0])
            scene = Scene([source], [], detector, coherent=True)
            result = trace(scene, dtype=dtype)
            field = result.field.detach().cpu().numpy()
            c = detector.pixel_centers().detach().double().cpu().numpy().astype(np.longdouble)
            k = 2 * np.pi / np.longdouble(lam * 1e-6)
            d = np.array([math.sin(theta), 0.0, math.cos(theta)], dtype=np.longdouble)
            exact = np.mod(k * (c @ d), 2 * np.pi)  # the wave's phase: k (x . d), 0 at the source's plane
            got = np.angle(field).astype(np.longdouble)
            error = np.abs(np.angle(np.exp(1j * (got - exact).astype(np.float64))))
            rows.append(dict(method=f"coherent trace, plane wave after {waves:.0e} wavelengths", dtype=str(dtype).replace("torch.", ""),
                             size=f"{L:.4g} mm", time_s=result.stats["seconds"], rate="-",
                             worst_error=float(error.max()), note="worst phase error at the pixels, rad"))
    return rows


def rows(quick=False):
    return huygens_rows(quick) + angular_spectrum_rows(quick) + phase_rows(quick)
