"""Otsu's threshold against closed forms; the Gaussian filter's σ in mm.

Otsu's level t maximises the between-class variance σ_B²(t) = w₀ w₁ (μ₁ − μ₀)². For a
continuous density f the optimum satisfies t = (μ₀(t) + μ₁(t)) / 2. With f(x) = 2x on [0, 1]
(F(x) = x²): w₀ = t², μ₀ = 2t/3, μ₁ = 2(1 − t³) / (3(1 − t²)), so the condition reads
(1 + t + t²) / (1 + t) = 2t, i.e. t² + t − 1 = 0: t = (√5 − 1)/2 = 0.6180..., the golden
ratio's inverse (neither the mean 2/3 nor the median 1/√2 of the density).
"""

import numpy as np
import pytest

from sunram_lab.imaging.filters import otsu_threshold, smooth

GOLDEN_T = (np.sqrt(5.0) - 1.0) / 2.0


def _triangular(n):
    """n values with density 2x on [0, 1]: the inverse CDF √u at evenly spaced u."""
    return np.sqrt((np.arange(n) + 0.5) / n)


@pytest.mark.parametrize("bins", [256, 1024, 4096])
def test_otsu_of_the_triangular_density_is_the_golden_section(bins):
    values = _triangular(1_000_000)
    bin_width = (values.max() - values.min()) / bins
    # the threshold is a bin edge: within one bin of the closed form
    assert otsu_threshold(values, bins=bins) == pytest.approx(GOLDEN_T, abs=bin_width)


def test_otsu_is_neither_the_mean_nor_the_median():
    values = _triangular(1_000_000)
    t = otsu_threshold(values, bins=4096)
    assert abs(t - values.mean()) > 0.04  # mean 2/3
    assert abs(t - np.median(values)) > 0.08  # median 1/√2


def test_otsu_of_a_uniform_ramp_is_its_midpoint_in_any_units():
    values = 40.0 + 200.0 * (np.arange(100_000) + 0.5) / 100_000  # uniform on [40, 240]
    assert otsu_threshold(values, bins=1000) == pytest.approx(140.0, abs=0.2)


def test_otsu_of_a_constant_image_is_that_value():
    assert otsu_threshold(np.full((4, 5, 6), 7.5)) == 7.5


def test_smooth_sigma_is_in_mm_per_axis():
    """A single bright voxel spreads with σ_vox = σ_mm / spacing along each axis."""
    img = np.zeros((41, 41, 41), np.float32)
    img[20, 20, 20] = 1.0
    out = smooth(img, (2.0, 1.0, 0.5), sigma_mm=2.0)
    x = np.arange(41) - 20
    for axis, sigma_vox in zip(range(3), (1.0, 2.0, 4.0), strict=True):
        profile = out.sum(axis=tuple(a for a in range(3) if a != axis))
        var = float((profile * x**2).sum() / profile.sum())
        assert var == pytest.approx(sigma_vox**2, rel=1e-3)
