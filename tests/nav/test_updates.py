"""Measurement models of the navigation filter: every Jacobian against central finite
differences through the error-state retraction (q * exp(dtheta), p + dp)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lunarsim.datasets.navsensors import sphere_raycaster
from lunarsim.datasets.orbits import gravity
from lunarsim.frames import MOON
from lunarsim.nav.imu_propagation import (
    _gravity1,
    matrix_from_quat,
    quat_from_rotvec,
    quat_mul,
    rotvec_from_quat,
)
from lunarsim.nav.measurements import CameraModel
from lunarsim.nav.updates import (
    altimeter_model,
    epipolar_model,
    feature_point_model,
    inertial_from_pf,
    los_model,
    position_fix_model,
    star_tracker_model,
)

R = MOON.radius_m
T = 123.0  # measurement time [s] (inertial and pf differ by the Moon's rotation)
EPS = 1e-6


def _retract(q, p, d):
    return quat_mul(q, quat_from_rotvec(d[0:3])), p + d[3:6]


def _fd(fun, n, eps=None):
    """Central differences; default steps 1e-6 rad for attitudes, 1e-2 m for positions
    (coordinates ~1.7e6 m: smaller steps drown in round-off)."""
    cols = []
    for k in range(n):
        e = np.zeros(n)
        e[k] = eps if eps is not None else (EPS if k % 6 < 3 else 1e-2)
        cols.append((np.asarray(fun(e)) - np.asarray(fun(-e))) / (2 * e[k]))
    return np.stack(cols, axis=-1)


@pytest.fixture(scope="module")
def pose():
    """A lander 2 km above the surface, body +z tilted 20 deg off nadir, camera = body axes
    rotated by a mount."""
    site_pf = R * np.array([np.cos(0.2), np.sin(0.2), 0.1])
    site_pf *= R / np.linalg.norm(site_pf)
    m = inertial_from_pf(T)
    up = m @ site_pf / R
    p = m @ site_pf + 2000.0 * up
    z = -up
    x = np.cross([0, 0, 1.0], z)
    x /= np.linalg.norm(x)
    r_ib = np.c_[x, np.cross(z, x), z] @ Rotation.from_euler("x", 20, degrees=True).as_matrix()
    q = Rotation.from_matrix(r_ib).as_quat()
    cam = CameraModel(800.0, 810.0, 511.5, 383.5, 1024, 768, Rotation.from_euler("zy", [5, -3], degrees=True))
    return q, p, cam


def _plane_raycaster(point_pf, normal_pf):
    n = normal_pf / np.linalg.norm(normal_pf)

    def cast(o, d):
        o, d = np.atleast_2d(o), np.atleast_2d(d)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        s = ((point_pf - o) @ n) / (d @ n)
        return np.where(s > 0, s, np.nan)

    return cast


def test_inertial_from_pf_is_the_trajectory_frame():
    from lunarsim.datasets.orbits import pf_from_inertial

    assert np.allclose(inertial_from_pf(T), pf_from_inertial(T).inv().as_matrix()[0], atol=1e-15)


def test_quaternion_helpers_match_scipy():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(5, 3))
    q = quat_from_rotvec(v)
    assert np.allclose(q, Rotation.from_rotvec(v).as_quat() * np.sign(Rotation.from_rotvec(v).as_quat()[:, 3:]))
    assert np.allclose(matrix_from_quat(q), Rotation.from_quat(q).as_matrix(), atol=1e-14)
    assert np.allclose(matrix_from_quat(q[0]), Rotation.from_quat(q[0]).as_matrix(), atol=1e-14)
    prod = quat_mul(q[0], q[1])
    assert np.allclose(Rotation.from_quat(prod).as_matrix(), (Rotation.from_quat(q[0]) * Rotation.from_quat(q[1])).as_matrix())
    assert np.allclose(rotvec_from_quat(q[2]), Rotation.from_quat(q[2]).as_rotvec())
    assert np.allclose(quat_from_rotvec(np.array([1e-9, 0, 0])), [5e-10, 0, 0, 1])


@pytest.mark.parametrize("j2", [False, True])
def test_point_gravity_is_the_trajectory_model(j2):
    p = np.array([1.2e6, -0.9e6, 0.8e6])
    assert np.allclose(_gravity1(p, MOON, j2), gravity(p, j2=j2)[0], rtol=1e-14, atol=0)


def test_star_tracker_jacobian(pose):
    q, p, _ = pose
    q_meas = quat_mul(q, quat_from_rotvec(np.array([1e-3, -2e-3, 5e-4])))
    r0, h, rm = star_tracker_model(q, q_meas, np.eye(3) * 1e-8)
    num = -_fd(lambda d: star_tracker_model(_retract(q, p, d)[0], q_meas, rm)[0], 15)
    assert np.allclose(num, h, atol=2e-3)  # first order: the error is O(|r|) = 2e-3
    assert np.allclose(r0, [1e-3, -2e-3, 5e-4], atol=1e-9)


def test_position_fix_jacobian_and_frame(pose):
    q, p, _ = pose
    m = inertial_from_pf(T)
    fix_pf = m.T @ (p + np.array([3.0, -4.0, 5.0]))
    cov_pf = np.diag([1.0, 4.0, 9.0])
    r, h, rm = position_fix_model(p, T, fix_pf, cov_pf)
    assert np.allclose(r, [3.0, -4.0, 5.0], atol=1e-6)
    num = -_fd(lambda d: position_fix_model(_retract(q, p, d)[1], T, fix_pf, cov_pf)[0], 15)
    assert np.allclose(num, h, atol=1e-6)
    assert np.allclose(np.linalg.eigvalsh(rm), [1, 4, 9])


@pytest.mark.parametrize(("normal", "terrain"), [("sphere", "sphere"), ("rays", "sphere"), ("rays", "tilted_plane")])
def test_altimeter_jacobian(pose, normal, terrain):
    q, p, _ = pose
    if terrain == "sphere":
        cast = sphere_raycaster(R)
    else:
        m = inertial_from_pf(T)
        below = m.T @ (p - 2000.0 * p / np.linalg.norm(p))
        cast = _plane_raycaster(below, m.T @ (p / np.linalg.norm(p)) + np.array([0.2, -0.1, 0.05]))
    b = np.array([0.1, 0.05, 1.0])
    b /= np.linalg.norm(b)
    r, h, rm = altimeter_model(q, p, T, 2500.0, 5.0, b, cast, normal=normal)
    num = -_fd(lambda d: altimeter_model(*_retract(q, p, d), T, 2500.0, 5.0, b, cast, normal=normal)[0], 15)
    # the ray-cast plane is a chord of the sphere (rays 25 m apart): normal error ~1e-5 rad
    rtol = 1e-4 if (normal, terrain) == ("rays", "sphere") else 1e-5
    assert np.allclose(num, h, rtol=rtol, atol=1e-6)
    assert abs(h[0, 0:3]).max() > 100  # attitude sensitivity is there (off-nadir ray)


def test_altimeter_miss_is_none(pose):
    q, p, _ = pose
    assert altimeter_model(q, p, T, 1.0, 1.0, np.array([0, 0, -1.0]), sphere_raycaster(R)) is None


def _landmarks(q, p, cam, n=6, seed=1):
    rng = np.random.default_rng(seed)
    uv = np.c_[rng.uniform(50, 970, n), rng.uniform(50, 720, n)]
    x_pf = feature_point_model(q, p, T, uv, cam, sphere_raycaster(R), normal="sphere")[0]
    return uv, x_pf @ inertial_from_pf(T).T


def test_los_jacobians(pose):
    q, p, cam = pose
    uv0, lm_i = _landmarks(q, p, cam)
    uv, jth, jp, jl, z = los_model(q, p, lm_i, cam)
    assert np.allclose(uv, uv0, atol=1e-6) and (z > 0).all()
    num = _fd(lambda d: los_model(*_retract(q, p, d), lm_i, cam)[0], 15)
    assert np.allclose(num[:, :, 0:3], jth, rtol=1e-5, atol=1e-4)
    assert np.allclose(num[:, :, 3:6], jp, rtol=1e-5, atol=1e-8)
    numl = _fd(lambda d: los_model(q, p, lm_i + d[None, :3], cam)[0], 3, eps=1e-2)
    assert np.allclose(numl, jl, rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("normal", ["sphere", "rays"])
def test_feature_point_jacobians(pose, normal):
    q, p, cam = pose
    m = inertial_from_pf(T)
    base = m.T @ (p - 2000.0 * p / np.linalg.norm(p))
    nrm = m.T @ (p / np.linalg.norm(p)) + np.array([0.1, 0.2, -0.1])
    cast = _plane_raycaster(base, nrm) if normal == "rays" else sphere_raycaster(R)
    uv = np.array([[100.0, 200.0], [700.0, 600.0], [511.5, 383.5]])
    x_pf, jth, jp, juv, jh = feature_point_model(q, p, T, uv, cam, cast, normal=normal)
    num = _fd(lambda d: feature_point_model(*_retract(q, p, d), T, uv, cam, cast, normal=normal)[0], 6)
    assert np.allclose(num[:, :, 0:3], jth, rtol=1e-4, atol=1e-2)
    assert np.allclose(num[:, :, 3:6], jp, rtol=1e-4, atol=1e-6)
    numuv = _fd(lambda d: feature_point_model(q, p, T, uv + d[None, :2], cam, cast, normal=normal)[0], 2, eps=1e-3)
    assert np.allclose(numuv, juv, rtol=1e-4, atol=1e-4)
    if normal == "rays":  # shift the plane along its normal
        n_pf = nrm / np.linalg.norm(nrm)
        numh = _fd(lambda d: feature_point_model(
            q, p, T, uv, cam, _plane_raycaster(base + d[0] * n_pf, nrm), normal=normal)[0], 1, eps=1e-3)
        assert np.allclose(numh[..., 0], jh, rtol=1e-5, atol=1e-6)


def test_epipolar_jacobian_and_zero_residual(pose):
    q2, p2, cam = pose
    q1 = quat_mul(q2, quat_from_rotvec(np.array([0.01, -0.02, 0.005])))
    p1 = p2 + np.array([150.0, -40.0, 300.0])
    uv1, lm_i = _landmarks(q1, p1, cam, n=8, seed=3)
    uv2 = los_model(q2, p2, lm_i, cam)[0]
    y, j, var = epipolar_model(q1, p1, q2, p2, uv1, uv2, cam, 0.5)
    assert np.abs(y).max() < 1e-12 and (var > 0).all()

    def fun(d):
        a, b = _retract(q2, p2, d[0:6])
        c, e = _retract(q1, p1, d[6:12])
        return epipolar_model(c, e, a, b, uv1, uv2, cam, 0.5)[0]

    num = _fd(fun, 12)
    assert np.allclose(num, j, rtol=1e-5, atol=1e-9)
    # noise: variance = sigma^2 |dy/duv|^2 over both images
    g = _fd(lambda d: epipolar_model(q1, p1, q2, p2, uv1 + d[None, 0:2], uv2 + d[None, 2:4], cam, 0.5)[0], 4, eps=1e-3)
    assert np.allclose(var, 0.25 * np.sum(g**2, axis=1), rtol=1e-6)
