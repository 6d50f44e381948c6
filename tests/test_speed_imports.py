"""What `run` does not need to import, and the constants that replace an import."""
import subprocess
import sys

import numpy as np
import pytest

from carttrack import uncertainty


def test_chi2_constants_are_scipys_bit_for_bit():
    from scipy.stats import chi2
    levels = sorted(set(uncertainty.RELIABILITY_LEVELS) | set(uncertainty.FIT_LEVELS) | set(uncertainty.NOMINAL_LEVELS))
    for dof in (1, 2):
        for a in levels:
            assert uncertainty.chi2_ppf(a, dof) == float(chi2.ppf(a, dof)), (a, dof)
    # other levels and dofs: scipy itself
    assert uncertainty.chi2_ppf(0.975, 3) == float(chi2.ppf(0.975, 3))
    rng = np.random.default_rng(0)
    x = rng.chisquare(2, 500)
    assert uncertainty.coverage(x, 0.95, 2) == float(np.mean(x <= chi2.ppf(0.95, 2)))
    with pytest.raises(ValueError):
        uncertainty.coverage(x, 1.0, 2)


def test_uncertainty_imports_without_scipy_stats():
    code = ("import sys, carttrack.uncertainty as u; import numpy as np; "
            "u.coverage(np.ones(3), 0.95, 2); print('scipy.stats' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
