"""Imported trajectories: CSV and PANGU flight files (parsing, frames, errors naming the line)."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lunarsim.datasets.config import TrajectoryConfig
from lunarsim.datasets.trajectory import build_trajectory
from lunarsim.datasets.trajio import (
    pangu_angles,
    read_csv_rows,
    read_pangu_flight,
    site_from_cam_pangu,
    write_pangu_flight,
)
from lunarsim.errors import InputError
from lunarsim.frames import MOON


def _write_csv(path, t, pos, quat, header=True):
    lines = ["t,x,y,z,qx,qy,qz,qw"] if header else []
    lines += [",".join(f"{v:.12g}" for v in (ti, *p, *q)) for ti, p, q in zip(t, pos, quat, strict=True)]
    path.write_text("\n".join(lines) + "\n")


def test_csv_site_frame_velocity_from_spline(tmp_path):
    # Straight descent in the site frame: x = 3 t, z = 1000 - 2 t  (m)
    t = np.linspace(0, 50, 51)
    pos = np.c_[3 * t, np.zeros_like(t), 1000 - 2 * t]
    q = np.tile(Rotation.from_euler("x", 180, degrees=True).as_quat(), (len(t), 1))
    f = tmp_path / "traj.csv"
    _write_csv(f, t, pos, q)
    cfg = TrajectoryConfig.model_validate({
        "site_lat_deg": 5.0, "site_lon_deg": 5.0,
        "motion": {"kind": "csv", "file": str(f), "frame": "site"}})
    tr = build_trajectory(cfg)
    st = tr.state(np.array([10.0, 25.5, 40.0]))
    v_site = tr.site.vector_from_pf(st.velocity_pf)
    assert v_site == pytest.approx(np.tile([3.0, 0, -2.0], (3, 1)), abs=1e-9)
    assert tr.site.from_pf(st.position_pf)[1] == pytest.approx([76.5, 0, 949.0], abs=1e-6)
    # attitude from the file: body z (site) = down
    assert tr.site.vector_from_pf(st.pf_from_body.apply([0, 0, 1.0])) == pytest.approx(
        np.tile([0, 0, -1.0], (3, 1)), abs=1e-12)
    # unaccelerated in the site frame -> specific force ~ minus gravity (plus tiny frame terms)
    assert np.linalg.norm(st.specific_force_body, axis=1) == pytest.approx(1.62, rel=0.02)


@pytest.mark.parametrize(
    "body, match",
    [
        ("0,1,2,3,0,0,0,1\n1,1,2,x3,0,0,0,1\n", r"traj\.csv:2: field z = 'x3'"),
        ("t,x,y,z,qx,qy,qz,qw\n0,1,2,3,0,0,0,1\n1,1,2,3,0,0,0\n", r"traj\.csv:3: 7 fields"),
        ("0,1,2,3,0,0,0,1\n0,1,2,3,0,0,0,1\n", r"traj\.csv:2: field t = 0\.0: expected times strictly"),
        ("0,1,2,3,0,0,0,0\n1,1,2,3,0,0,0,1\n", r"traj\.csv:1: fields qx\.\.qw"),
        ("time,x,y,z,qx,qy,qz,qw\n", r"traj\.csv:1: header"),
        ("# only a comment\n0,1,2,3,0,0,0,1\n", r"1 trajectory sample"),
        ("0,1,2,3,0,0,0,1\n1,nan,2,3,0,0,0,1\n", r"traj\.csv:2: field x = 'nan'"),
    ],
)
def test_malformed_csv_names_line_and_field(tmp_path, body, match):
    f = tmp_path / "traj.csv"
    f.write_text(body)
    with pytest.raises(InputError, match=match):
        read_csv_rows(f)


def test_pangu_angle_convention():
    # pitch -90: looking straight down; yaw 0: looking north, yaw 90: west (counter-clockwise)
    down = site_from_cam_pangu(0.0, -90.0, 0.0)
    assert down.apply([0, 0, 1.0])[0] == pytest.approx([0, 0, -1.0], abs=1e-12)
    north = site_from_cam_pangu(0.0, 0.0, 0.0)
    assert north.apply([0, 0, 1.0])[0] == pytest.approx([0, 1.0, 0], abs=1e-12)
    assert north.apply([0, -1.0, 0])[0] == pytest.approx([0, 0, 1.0], abs=1e-12)  # image up = up
    assert north.apply([1.0, 0, 0])[0] == pytest.approx([1.0, 0, 0], abs=1e-12)  # right = east
    west = site_from_cam_pangu(90.0, 0.0, 0.0)
    assert west.apply([0, 0, 1.0])[0] == pytest.approx([-1.0, 0, 0], abs=1e-12)
    # PANGU's public sample client: from (192.257, 192.257, 126.785) yaw 135, pitch -25 looks
    # at the model origin.
    p = np.array([192.257, 192.257, 126.785])
    b = site_from_cam_pangu(135.0, -25.0, 0.0).apply([0, 0, 1.0])[0]
    assert math.degrees(math.acos(b @ (-p / np.linalg.norm(p)))) < 0.01
    ang = np.array([[30.0, -60.0, 10.0], [-120.0, 20.0, -5.0]])
    back = pangu_angles(site_from_cam_pangu(ang[:, 0], ang[:, 1], ang[:, 2]))
    assert back == pytest.approx(ang, abs=1e-9)


def test_pangu_flight_round_trip_trajectory(tmp_path):
    f = tmp_path / "descent.fli"
    pos = np.c_[np.linspace(-500, 0, 11), np.zeros(11), np.linspace(800, 100, 11)]
    ang = np.c_[np.zeros(11), np.full(11, -70.0), np.zeros(11)]
    write_pangu_flight(f, pos, ang)
    p2, a2 = read_pangu_flight(f)
    assert p2 == pytest.approx(pos) and a2 == pytest.approx(ang)
    cfg = TrajectoryConfig.model_validate({
        "site_lat_deg": -10.0, "site_lon_deg": 40.0,
        "motion": {"kind": "pangu_flight", "file": f.name, "frame_rate_hz": 2.0}})
    tr = build_trajectory(cfg, base_dir=tmp_path)
    assert tr.t_end == pytest.approx(5.0)
    cam_pos, pf_from_cam = tr.camera_pose([1.0])
    assert tr.site.from_pf(cam_pos)[0] == pytest.approx(pos[2], abs=1e-6)
    bore_site = tr.site.vector_from_pf(pf_from_cam.apply([0, 0, 1.0]))[0]
    assert math.degrees(math.asin(bore_site[2])) == pytest.approx(-70.0, abs=1e-9)
    alt = np.linalg.norm(cam_pos[0]) - MOON.radius_m
    assert alt == pytest.approx(pos[2, 2], abs=1.0)


@pytest.mark.parametrize(
    "body, match",
    [
        ("start 1 2 3 0 -90 0\nstart 1 2 3 0 -90\n", r"flight\.fli:2: field roll missing"),
        ("start 1 2 3 0 -90 0\n\n# c\nstart 1 2 q 0 -90 0\n", r"flight\.fli:4: field Z = 'q'"),
        ("start 1 2 3 0 -90 0\nstrat 1 2 3 0 -90 0\n", r"flight\.fli:2: command 'strat'"),
        ("start 1 2 3 0 -90 0 7\nstart 1 2 3 0 -90 0\n", r"flight\.fli:1: 7 values"),
        ("start 1 2 3 0 -90 0\n", r"1 'start' line"),
    ],
)
def test_malformed_flight_file_names_line(tmp_path, body, match):
    f = tmp_path / "flight.fli"
    f.write_text(body)
    with pytest.raises(InputError, match=match):
        read_pangu_flight(f)


def test_missing_file_is_reported(tmp_path):
    cfg = TrajectoryConfig.model_validate({"motion": {"kind": "csv", "file": "nope.csv"}})
    with pytest.raises(InputError, match="nope.csv.*file not found"):
        build_trajectory(cfg, base_dir=tmp_path)
