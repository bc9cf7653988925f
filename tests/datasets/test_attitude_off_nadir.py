"""The nadir attitude law's off-nadir tilt (the viewing-angle study): the boresight leans from
nadir towards the flight direction by exactly the configured angle."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from lunarsim.datasets.config import TrajectoryConfig
from lunarsim.datasets.trajectory import build_trajectory


def _traj(**attitude):
    cfg = TrajectoryConfig.model_validate({
        "site_lat_deg": 10.0, "site_lon_deg": 20.0, "motion": {"kind": "powered_descent"},
        "attitude": {"kind": "nadir", **attitude}})
    return build_trajectory(cfg)


@pytest.mark.parametrize("deg", [0.0, 20.0, 60.0])
def test_boresight_is_off_nadir_by_the_angle_towards_the_flight_direction(deg):
    traj = _traj(off_nadir_deg=deg)
    t = np.linspace(traj.t_start + 10.0, traj.t_end - 60.0, 7)
    st = traj.state(t)
    p_pf, pf_from_cam = traj.camera_pose(t)
    b = pf_from_cam.apply([0.0, 0.0, 1.0])
    nadir = -st.position_pf / np.linalg.norm(st.position_pf, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(np.sum(b * nadir, axis=1), -1, 1)))
    assert np.allclose(ang, deg, atol=1e-9)
    if deg:
        # the lean is along the horizontal velocity (forward), not across it
        v_h = st.velocity_pf - np.sum(st.velocity_pf * nadir, axis=1, keepdims=True) * nadir
        lean = b - np.sum(b * nadir, axis=1, keepdims=True) * nadir
        cosang = np.sum(lean * v_h, axis=1) / np.linalg.norm(lean, axis=1) / np.linalg.norm(v_h, axis=1)
        assert np.all(cosang > math.cos(math.radians(10.0)))


def test_mount_tilt_does_not_change_a_pointed_view_and_off_nadir_needs_the_nadir_law():
    a, b = _traj(camera_tilt_deg=0.0), _traj(camera_tilt_deg=45.0)
    t = np.array([a.t_start + 100.0])
    assert np.allclose(a.camera_pose(t)[1].as_matrix(), b.camera_pose(t)[1].as_matrix(), atol=1e-12)
    with pytest.raises(ValidationError, match="off_nadir_deg"):
        TrajectoryConfig.model_validate({"motion": {"kind": "powered_descent"},
                                         "attitude": {"kind": "target", "off_nadir_deg": 30.0}})
