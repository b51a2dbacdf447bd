"""Indices of refraction: constants and Sellmeier glasses.

A material disperses only if it is a `Glass`; a scene with none traces one wavelength
and never creates a per-ray wavelength tensor.
"""
import torch


class Glass:
    """A glass by its Sellmeier equation, n^2 = 1 + sum B_i L^2 / (L^2 - C_i), L in micrometres."""

    dispersive = True

    def __init__(self, name, b, c):
        self.name, self.b, self.c = name, tuple(b), tuple(c)

    def index(self, wavelength_nm):
        """Index of refraction at wavelengths in nanometres (number or tensor)."""
        w = torch.as_tensor(wavelength_nm, dtype=torch.get_default_dtype()) if not isinstance(wavelength_nm, torch.Tensor) else wavelength_nm
        l2 = (w / 1000.0) ** 2
        n2 = 1.0
        for b, c in zip(self.b, self.c):
            n2 = n2 + b * l2 / (l2 - c)
        return torch.sqrt(n2)

    def __repr__(self):
        return f"Glass({self.name!r})"


class Constant:
    """A fixed index of refraction."""

    dispersive = False

    def __init__(self, n):
        n = float(n)
        if not n > 0:
            raise ValueError(f"ior: expected a positive number, got {n}")
        self.n = n
        self.name = f"n = {n:g}"

    def index(self, wavelength_nm=None):
        return self.n

    def __repr__(self):
        return f"Constant({self.n:g})"


# Sellmeier coefficients (B1..B3, C1..C3 in um^2).
GLASSES = {
    # SCHOTT optical glass data sheet, N-BK7 (n_d = 1.5168 at 587.6 nm).
    "N-BK7": Glass("N-BK7", (1.03961212, 0.231792344, 1.01046945), (0.00600069867, 0.0200179144, 103.560653)),
    # SCHOTT optical glass data sheet, N-SF11 (n_d = 1.78472).
    "N-SF11": Glass("N-SF11", (1.73759695, 0.313747346, 1.89878101), (0.013188707, 0.0623068142, 155.23629)),
    # I. H. Malitson, JOSA 55(10), 1205 (1965), fused silica (n_d = 1.4585).
    "FUSED-SILICA": Glass("FUSED-SILICA", (0.6961663, 0.4079426, 0.8974794), (0.0684043 ** 2, 0.1162414 ** 2, 9.896161 ** 2)),
}


def glass(name):
    """A glass of the catalogue by name (case-insensitive)."""
    key = str(name).upper()
    if key not in GLASSES:
        raise ValueError(f"glass: expected one of {', '.join(sorted(GLASSES))}, got {name!r}")
    return GLASSES[key]
