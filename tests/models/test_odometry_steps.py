"""Wheel-angle differencing: one step at a time gives the numbers of the whole stream."""

from __future__ import annotations

import numpy as np

from vslam_fg.models.odometry import steps_from_wheel_angles
from vslam_fg.sim.scenario import load_scenario


def test_one_step_path_equals_the_stream_path() -> None:
    rb = load_scenario("office").robots[0]
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.integers(9_000_000, 11_000_000, 400)).astype(np.int64)
    angles = np.cumsum(rng.normal(0.02, 0.01, (400, 2)), axis=0)
    full = steps_from_wheel_angles(t, angles, rb.wheels, rb.wheel_noise)
    assert len(full) == 399
    for k in range(399):
        one = steps_from_wheel_angles(t[k : k + 2], angles[k : k + 2], rb.wheels, rb.wheel_noise)
        assert one.ds_m[0] == full.ds_m[k] and one.dtheta_rad[0] == full.dtheta_rad[k], k
        np.testing.assert_array_equal(one.cov[0], full.cov[k])
        assert (one.t0_ns[0], one.t1_ns[0]) == (full.t0_ns[k], full.t1_ns[k])
