"""Shared test set-up: every test runs on arch=cpu in one Taichi runtime, in f64 unless the
environment variable TDEM_TEST_PRECISION names another simulation.precision (test_precision.py
runs the closed-form cases again in "mixed" that way)."""

import os

import numpy as np
import pytest

from tdem.solver import runtime

PRECISION = os.environ.get("TDEM_TEST_PRECISION", "f64")


@pytest.fixture(scope="session", autouse=True)
def taichi_cpu():
    runtime.init("cpu", precision=PRECISION)
    return "cpu"

# Round-off bounds in either precision. A bound that is round-off in f64 (1e-12 relative: about
# 4,500 f64 ulps) is the same count of the real type's ulps in mixed precision (5.4e-4 relative: the
# law's inputs and arithmetic are f32 there); REAL rounds a value as the device stores it.
REAL = np.float32 if PRECISION == "mixed" else np.float64


def round_off(f64_bound: float) -> float:
    """``f64_bound`` (a round-off bound in f64) scaled to the real type's machine epsilon."""
    return f64_bound * float(np.finfo(REAL).eps / np.finfo(np.float64).eps)
