"""The compiled Gaussian generator against scipy's normal distribution."""

import numpy as np
import pytest
from scipy import stats

from sim_backend.noise import gaussian_noise


@pytest.fixture(scope="module")
def sample():
    return gaussian_noise(11, 1_000_000, 1.0)


def test_distribution_is_standard_normal(sample):
    assert stats.kstest(sample, "norm").pvalue > 1e-3
    n = sample.size
    assert abs(sample.mean()) < 5 / np.sqrt(n)
    assert abs(sample.std() - 1.0) < 5 / np.sqrt(2 * n)
    assert abs(stats.skew(sample)) < 5 * np.sqrt(6 / n)
    assert abs(stats.kurtosis(sample)) < 5 * np.sqrt(24 / n)


def test_tails_beyond_the_ziggurat_base_have_normal_mass(sample):
    # 3.654 is where the 256-layer ziggurat hands over to its tail algorithm
    for x in (2.0, 3.654, 4.0):
        want = 2 * stats.norm.sf(x) * sample.size
        got = np.count_nonzero(np.abs(sample) > x)
        assert abs(got - want) < 5 * np.sqrt(want), x


def test_successive_samples_are_uncorrelated(sample):
    for lag in (1, 2, 7):
        r = np.corrcoef(sample[:-lag], sample[lag:])[0, 1]
        assert abs(r) < 5 / np.sqrt(sample.size)


def test_seeded_scaled_and_sized():
    a = gaussian_noise(3, 1000, 2e-9)
    np.testing.assert_array_equal(a, gaussian_noise(3, 1000, 2e-9))
    np.testing.assert_array_equal(a[:10], gaussian_noise(3, 10, 2e-9))
    assert not np.array_equal(a, gaussian_noise(4, 1000, 2e-9))
    np.testing.assert_allclose(gaussian_noise(3, 1000, 1.0) * 2e-9, a, rtol=1e-15)
    assert gaussian_noise(-1, 5, 1.0).shape == (5,) and gaussian_noise(0, 0, 1.0).size == 0
    with pytest.raises(ValueError, match="^n:"):
        gaussian_noise(0, -1, 1.0)
