"""Test configuration: float64 everywhere, strict promotion, warnings are errors.

float64 is switched on here, by the tests, never by the library on import.
"""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import pathlib  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

# Three problems built and solved (IPOPT, tol 1e-6) by an independent
# implementation of the SPEC; see data/reference/README.md for their keys.
REFERENCE_DIR = pathlib.Path(__file__).resolve().parent / "data" / "reference"


@pytest.fixture(scope="session")
def reference():
    """Load a reference problem (independent implementation of SPEC) by stem."""
    if not REFERENCE_DIR.is_dir():
        pytest.fail(f"reference problems not found at {REFERENCE_DIR}")

    def load(stem):
        with np.load(REFERENCE_DIR / f"{stem}.npz", allow_pickle=False) as d:
            return {k: d[k] for k in d.files}

    return load
