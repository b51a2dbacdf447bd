"""Shared pytest setup for the core tests.

The references the tests compare against are written inside each test file, in
float64 numpy, independently of core/ (no test imports a helper from core to build
its expected values).
"""
import os
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

FLOAT_DTYPES = [torch.float32, torch.float64]


@pytest.fixture(params=FLOAT_DTYPES, ids=["float32", "float64"])
def dtype(request):
    return request.param


def _devices():
    devices = ["cpu"]
    if torch.cuda.is_available():
        devices.append("cuda")
    return devices


@pytest.fixture(params=_devices())
def device(request):
    return torch.device(request.param)
