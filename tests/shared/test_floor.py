import numpy as np
import pytest

from shared.floor import FloorError, estimate_floor_from_gaussians, estimate_floor_height
from shared.gaussians import GaussianMap


def test_floor_estimate_prefers_lowest_strong_mode():
    rng = np.random.default_rng(3)
    z = np.r_[rng.normal(0.3, 0.004, 5000), rng.normal(1.05, 0.004, 3000), rng.uniform(0.3, 2.8, 4000),
              rng.normal(0.1, 0.01, 50)]  # floor, table top, walls, a little noise below the floor
    assert abs(estimate_floor_height(z) - 0.3) < 0.01
    with pytest.raises(FloorError):
        estimate_floor_height(z, below=-1.0)


def test_floor_from_gaussians_weights_flat_splats():
    rng = np.random.default_rng(0)
    n_floor, n_wall = 2000, 6000
    floor = np.c_[rng.uniform(0, 4, (n_floor, 2)), np.full(n_floor, -0.4)]
    # many more wall splats, standing (thin in x, tall in z), all the way down to 0.2 m below the floor
    wall = np.c_[np.full(n_wall, 4.0), rng.uniform(0, 4, n_wall), rng.uniform(-0.6, 2.0, n_wall)]
    means = np.r_[floor, wall]
    scales = np.r_[np.tile([0.03, 0.03, 0.002], (n_floor, 1)), np.tile([0.002, 0.03, 0.03], (n_wall, 1))]
    g = GaussianMap.from_activated(means, np.full((len(means), 3), 0.5), scales, 0.9)
    z = estimate_floor_from_gaussians(g.means, g.covariances(), g.opacities())
    assert abs(z + 0.4) < 0.02
