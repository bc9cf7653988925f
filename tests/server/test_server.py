"""``lunarsim serve``: the PANGU protocol over loopback against a tiny scene (issue 15).

One server (a 32 x 24 camera over a 1.2 km patch at 20 m, spp 1) is shared by the module.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import threading
import warnings

import numpy as np
import pytest

from lunarsim.config import load_scenario
from lunarsim.server import codec
from lunarsim.server import conventions as conv
from lunarsim.server.client import Client, ServerError, fly, read_pgm
from lunarsim.server.codec import ErrorCode, Msg
from lunarsim.server.server import PanguServer
from lunarsim.server.service import SceneService, encode_image, range_levels

SETS = ["seed=5", "render.spp=1", "camera.width_px=32", "camera.height_px=24", "render.patch_extent_m=1200",
        "render.patch_resolution_m=20", "camera.view.altitude_m=900", "terrain.craters.d_min_m=20",
        "camera.sensor.read_noise_e=0", "camera.sensor.dark_current_e_per_s=0", "camera.sensor.dsnu_e=0",
        "camera.sensor.prnu_percent=0"]  # fmt: skip


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(None, SETS)


@pytest.fixture(scope="module")
def server(scenario):
    srv = PanguServer(SceneService(scenario), "127.0.0.1", 0)
    th = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    th.start()
    yield srv
    srv.shutdown()
    srv.server_close()


@pytest.fixture
def client(server):
    with Client("127.0.0.1", server.port, timeout_s=60) as c:
        yield c


def _raw(server) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", server.port), timeout=30)
    s.sendall(codec.ulong(codec.VERSION_KNOWN))
    assert s.recv(4) == codec.ulong(codec.Reply.OKAY)
    return s


# --------------------------------------------------------------------------- codec


def test_float_and_double_words_follow_pan_socket_io():
    # 1.0f: sign 0, exponent 127, fraction 0 -> word 0x7f; -1.0f sets bit 8 (sign after exponent).
    assert codec.encode_floats([1.0, -1.0]) == bytes.fromhex("0000007f0000017f")
    # 1.0: exponent 1023 in the low word, sent first.
    assert codec.encode_doubles([1.0]) == bytes.fromhex("000003ff00000000")
    rng = np.random.default_rng(0)
    x = rng.standard_normal(1000).astype(np.float32) * np.float32(1e20) ** rng.uniform(-1, 1, 1000).astype(np.float32)
    assert np.array_equal(codec.decode_floats(codec.encode_floats(x)), x)
    d = rng.standard_normal(1000) * 10.0 ** rng.uniform(-300, 300, 1000)
    assert np.array_equal(codec.decode_doubles(codec.encode_doubles(d)), d)


def test_codec_decodes_a_stream_and_refuses_unknown_and_oversized():
    data = (codec.encode_request(Msg.SET_SUN_BY_DEGREES, 1.5e11, 30.0, 45.0) + codec.ulong(9999)
            + codec.encode_request(Msg.GET_ELEVATIONS, array=[[1, 2, 3], [4, 5, 6]])
            + codec.ulong(Msg.GET_POINTS) + codec.ulong(10**9))  # fmt: skip
    out = codec.decode_stream(data)
    assert out[0].msg is Msg.SET_SUN_BY_DEGREES and out[0].args == (1.5e11, 30.0, 45.0)
    assert isinstance(out[1], codec.ProtocolError) and out[1].code is ErrorCode.UNKNOWN_MESSAGE
    assert np.array_equal(out[2].array, [[1, 2, 3], [4, 5, 6]])
    assert out[3].code is ErrorCode.TOO_LARGE and out[3].drain is None


def test_codec_fuzz_never_raises_anything_else():
    rng = np.random.default_rng(1)
    known = np.array([int(m) for m in Msg])
    for _ in range(2000):
        head = codec.ulong(int(rng.choice(known)) if rng.random() < 0.7 else int(rng.integers(0, 2**32)))
        body = rng.integers(0, 256, int(rng.integers(0, 200)), dtype=np.uint8).tobytes()
        for item in codec.decode_stream(head + body):
            assert isinstance(item, codec.Request | codec.ProtocolError)


def test_image_encodings():
    dn = np.array([[0, 1000], [4095, 2048]], dtype=np.uint16)
    assert encode_image(dn, 4095, "pgm") == b"P5\n2 2\n4095\n" + dn.astype(">u2").tobytes()
    assert np.array_equal(read_pgm(encode_image(dn, 4095, "pgm")), dn)
    grey = np.array([[0, 62], [255, 128]], dtype=np.uint8)  # round(dn * 255 / 4095)
    assert encode_image(dn, 4095, "raw") == grey.tobytes()
    assert encode_image(dn, 4095, "ppm") == b"P6\n2 2\n255\n" + np.repeat(grey, 3).tobytes()
    assert encode_image(grey, 255, "pgm") == b"P5\n2 2\n255\n" + grey.tobytes()


# --------------------------------------------------------------------------- conventions


def test_pangu_angles_match_the_public_sample_client():
    """The library's sample client looks from (192, 192, 127) at yaw 135, pitch -25 back at the
    model origin, and straight down at pitch -90."""
    p = conv.pose_from_euler([192.257, 192.257, 126.785], math.radians(135), math.radians(-25), 0.0)
    boresight = p.site_from_cam.apply([0.0, 0.0, 1.0])
    to_origin = -p.position_site / np.linalg.norm(p.position_site)
    assert np.degrees(np.arccos(boresight @ to_origin)) < 0.01
    down = conv.pose_from_euler([0, 0, 600], 0.0, math.radians(-90), 0.0)
    assert np.allclose(down.site_from_cam.apply([0.0, 0.0, 1.0]), [0, 0, -1], atol=1e-12)
    from lunarsim.datasets.trajio import site_from_cam_pangu

    assert np.allclose(p.site_from_cam.as_matrix(), site_from_cam_pangu(135.0, -25.0, 0.0)[0].as_matrix())
    q = conv.quaternion_of_pose(p)
    # the quaternion is the camera-base-to-world rotation of the same yaw/pitch/roll
    base = conv.pose_from_quaternion([0, 0, 0], [1, 0, 0, 0])
    assert np.allclose(base.site_from_cam.apply([[0, 0, 1], [1, 0, 0]]), [[0, 1, 0], [1, 0, 0]], atol=1e-12)
    assert np.allclose(conv.pose_from_quaternion(p.position_site, q).site_from_cam.as_matrix(),
                       p.site_from_cam.as_matrix(), atol=1e-12)  # fmt: skip


# --------------------------------------------------------------------------- messages


def test_handshake_accepts_1x_and_refuses_other_versions(server):
    for v in (0x100, 0x114, 0x130):
        with Client("127.0.0.1", server.port, version=v) as c:
            assert c.echo(b"v") == b"v"
    s = socket.create_connection(("127.0.0.1", server.port), timeout=30)
    s.sendall(codec.ulong(0x999))
    code, ecode = struct.unpack(">II", s.recv(8))
    assert code == codec.Reply.ERROR and ecode == ErrorCode.BAD_VERSION
    s.close()


def test_image_echo_and_camera(client, scenario):
    pgm = client.get_image()
    assert pgm.startswith(b"P5\n32 24\n%d\n" % scenario.camera.sensor.max_dn)
    img = read_pgm(pgm)
    assert img.shape == (24, 32) and img.mean() > scenario.camera.sensor.black_level_dn + 5
    assert client.echo(b"\x00\xffhello") == b"\x00\xffhello"
    props = client.get_camera_properties(0)
    assert (props["width"], props["height"]) == (32, 24)
    assert props["hfov_rad"] == pytest.approx(math.radians(scenario.camera.fov_deg))
    assert client.get_camera_properties(7) is None
    assert client.get_viewpoint_by_camera(7) == b""
    assert read_pgm(client.get_viewpoint_by_camera(0)).shape == (24, 32)
    client.select_camera(0)
    with pytest.raises(ServerError):
        client.select_camera(3)
    t, ok = client.get_time_tag()
    assert ok and t > 1.6e15  # microseconds since 1970


def test_range_image_levels_and_texture(client):
    client.set_viewpoint_by_degrees(10.0, 20.0, 800.0, 0.0, -90.0, 0.0)
    h, _ = client.get_elevation()
    lv = read_pgm(client.get_range_image(512.0, 1 / 512))
    centre = lv[11:13, 15:17].astype(float).mean()
    assert 512.0 + centre / 65535 * 512.0 == pytest.approx(h, abs=5.0)  # nadir: range ~ height
    tex = read_pgm(client.get_range_texture())
    assert tex.shape == (1, 65536) and tex[0, 0] == 0 and tex[0, -1] == 65535


def test_viewpoint_families_agree(client):
    """Degrees (single, double), radians and quaternions (single, double), set and get, all give
    the same pose: the same camera properties and byte-identical range images."""
    x, y, z, yw, pi, rl = 30.0, -40.0, 700.0, 30.0, -60.0, 10.0
    client.set_viewpoint_by_degrees(x, y, z, yw, pi, rl)
    ref = client.get_camera_properties()
    q = ref["quaternion"]
    want = client.get_range_image(500.0, 1 / 1000)
    calls = [
        lambda: client.set_viewpoint_by_degrees_s(x, y, z, yw, pi, rl),
        lambda: client.set_viewpoint_by_radians(x, y, z, *np.radians([yw, pi, rl])),
        lambda: client.set_viewpoint_by_quaternion(x, y, z, *q),
        lambda: client.get_viewpoint_by_degrees_d(x, y, z, yw, pi, rl),
        lambda: client.get_viewpoint_by_radians(x, y, z, *np.radians([yw, pi, rl])),
        lambda: client.get_viewpoint_by_quaternion_d(x, y, z, *q),
    ]
    for call in calls:
        client.set_viewpoint_by_degrees(0, 0, 900, 0, -90, 0)  # move away in between
        call()
        p = client.get_camera_properties()
        assert np.allclose(p["position"], [x, y, z]) and np.allclose(p["quaternion"], q, atol=1e-9)
        assert client.get_range_image(500.0, 1 / 1000) == want
    for call in (lambda: client.get_viewpoint_by_degrees_s(x, y, z, yw, pi, rl),
                 lambda: client.get_viewpoint_by_quaternion_s(x, y, z, *q),
                 lambda: client.set_viewpoint_by_quaternion_s(x, y, z, *q)):  # fmt: skip
        call()  # single precision: the same pose to float32 accuracy
        p = client.get_camera_properties()
        assert np.allclose(p["position"], [x, y, z], atol=1e-4) and np.allclose(p["quaternion"], q, atol=1e-6)


def test_elevations_points_and_lidar_are_one_terrain(client):
    client.set_viewpoint_by_degrees(10.0, 20.0, 800.0, 0.0, -90.0, 0.0)
    h, ok = client.get_elevation()
    zs, oks = client.get_surface_elevation(10.0, 20.0)
    assert ok and oks and h == pytest.approx(800.0 - zs, abs=1e-3) and abs(zs) < 200
    e, ev = client.get_elevations([[10.0, 20.0, 800.0], [10.0, 20.0, 900.0], [1e6, 0.0, 100.0]])
    assert list(ev) == [True, True, False] and e[0] == pytest.approx(h) and e[1] == pytest.approx(h + 100, abs=1e-3)
    xy = [[10.0, 20.0], [-100.0, 50.0], [200.0, -300.0]]
    zz, okz = client.get_surface_elevations(xy)
    assert okz.all() and zz[0] == pytest.approx(zs)
    p, okp = client.get_point(0.0, 0.0, -1.0)
    assert okp and np.allclose(p, [10.0, 20.0, zs], atol=1e-3)
    lp, okl = client.lookup_point(0.5, 0.5)  # the image centre of a nadir view
    assert okl and np.allclose(lp, p, atol=1e-2)
    pts, okps = client.lookup_points([[0.5, 0.5], [0.0, 0.0], [1.0, 1.0]])
    assert okps.all() and np.allclose(pts[0], lp, atol=1e-3)
    assert pts[1][0] < 10.0 and pts[1][1] < 20.0 and pts[2][0] > 10.0 and pts[2][1] > 20.0  # (0,0): bottom left
    gp, okg = client.get_points([[0, 0, -1], [0.1, 0.2, -1], [0, 0, 1]])
    assert list(okg) == [True, True, False] and np.allclose(gp[0], p, atol=1e-3)
    r, c = client.get_lidar_pulse_result(10.0, 20.0, 800.0, 0.0, 0.0, -1.0)
    assert r == pytest.approx(h, abs=1e-3) and 0.5 < c <= 1.0
    assert client.get_lidar_pulse_result(10.0, 20.0, 800.0, 0.0, 0.0, 1.0) == (-1.0, 0.0)
    dem, okd = client.get_surface_patch(10.0, 20.0, 3, 2, 15.0, math.radians(30))
    assert okd.all() and dem.shape == (2, 3)
    c30, s30 = math.cos(math.radians(30)), math.sin(math.radians(30))
    u, v = 15.0, -7.5  # sample (i=2, j=0): local (+d, -d/2)
    z2, _ = client.get_surface_elevation(10.0 + c30 * u - s30 * v, 20.0 + s30 * u + c30 * v)
    assert dem[0, 2] == pytest.approx(z2, abs=1e-4)


def test_lidar_scan_and_view_as_dem(client):
    client.set_viewpoint_by_degrees(10.0, 20.0, 800.0, 0.0, -90.0, 0.0)
    q = client.get_camera_properties()["quaternion"]
    r0, c0 = client.get_lidar_pulse_result(10.0, 20.0, 800.0, 0.0, 0.0, -1.0)
    with pytest.raises(ServerError, match="SET_LIDAR_PARAMETERS"):
        client.get_lidar_measurement(10.0, 20.0, 800.0, *q)
    client.set_lidar_parameters(3.0, 1.5, 3, 3, 0, 0, 1, 1, 0, 0b11, 0.0, 0.0, 0.1)
    for double in (True, False):
        words, res = client.get_lidar_measurement(10.0, 20.0, 800.0, *q, double=double)
        assert struct.unpack(">II", words[8:16]) == (3, 3) and res.shape == (2, 9, 2)
        assert res[0, 4, 0] == pytest.approx(r0, abs=1e-3) and res[0, 4, 1] == pytest.approx(c0, abs=1e-4)
        assert res[1, 4].tolist() == [0.0, 0.0] and res[1, 0] == pytest.approx([-1.0, 0.5])  # top left first
        assert (res[0, :, 0] > 700).all() and (res[0, :, 0] < 900).all()
    with pytest.raises(ServerError, match="instantaneous"):
        client.get_lidar_measurement(10.0, 20.0, 800.0, *q, (1.0,) + (0.0,) * 17)
    with pytest.raises(ServerError, match="scan type"):
        client.set_lidar_parameters(3.0, 1.5, 3, 3, 0, 0, 1, 1, 5, 0b11, 0.0, 0.0, 0.1)
    dem, ok = client.get_view_as_dem(1, 3, 3, 10.0, 10.0, 800.0)
    assert ok.all()
    for (row, col), (x, y) in {(1, 1): (10.0, 20.0), (0, 1): (10.0, 30.0), (1, 2): (20.0, 20.0)}.items():
        assert dem[row, col] == pytest.approx(client.get_surface_elevation(x, y)[0], abs=1e-3)  # top row: north
    with pytest.raises(ServerError):
        client.get_view_as_dem(1, 10**6, 10**6, 1.0, 1.0, 0.0)


def test_field_of_view_aspect_and_sun(client):
    client.set_viewpoint_by_degrees(0.0, 0.0, 900.0, 0.0, -90.0, 0.0)
    lit = read_pgm(client.get_image()).astype(float).mean()
    client.set_field_of_view_by_degrees(30.0)
    client.set_aspect_ratio(2.0)
    p = client.get_camera_properties()
    fx = 16 / math.tan(math.radians(15))
    assert p["hfov_rad"] == pytest.approx(math.radians(30)) and p["vfov_rad"] == pytest.approx(2 * math.atan(12 / (2 * fx)))
    client.set_field_of_view_by_radians(math.radians(50.0))
    assert client.get_camera_properties()["hfov_rad"] == pytest.approx(math.radians(50))
    with pytest.raises(ServerError):
        client.set_field_of_view_by_degrees(180.0)
    client.set_sun_by_degrees(1.495978707e11, 90.0, -10.0)  # below the horizon: a dark frame
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the renderer's "Sun below the horizon"
        dark = read_pgm(client.get_image()).astype(float).mean()
    assert dark < lit
    client.set_sun_by_radians(1.495978707e11, math.radians(90.0), math.radians(40.0))
    assert read_pgm(client.get_image()).astype(float).mean() > dark
    with pytest.raises(ServerError):
        client.set_sun_by_degrees(-1.0, 0.0, 30.0)


# --------------------------------------------------------------------------- robustness


def test_bad_and_unknown_messages_get_errors_and_the_connection_stays_usable(client):
    cases = [codec.ulong(9999),  # unknown number
             codec.encode_request(Msg.SET_SKY_TYPE, 2),  # known, not supported (body consumed)
             codec.encode_request(Msg.GET_RADAR_RESPONSE, *[0] * 4, *[0.0] * 15, *[0] * 13),
             codec.encode_request(Msg.SET_VIEWPOINT_BY_DEGREES_D, math.nan, 0, 900, 0, -90, 0),
             codec.encode_request(Msg.SET_VIEWPOINT_BY_QUATERNION_D, 0, 0, 900, 0, 0, 0, 0),
             codec.encode_request(Msg.GET_VIEWPOINT_BY_DEGREES_D, 0, 0, -500, 0, -90, 0),  # underground
             codec.encode_request(Msg.SET_VIEWPOINT_BY_DEGREES_S, 3e38, 0, 900, 0, -90, 0),  # too far
             codec.encode_request(Msg.LOOKUP_POINT, 2.0, 0.5),
             codec.encode_request(Msg.GET_SURFACE_PATCH, 0, 0.0, 0.0, 10**6, 10**6, 1.0, 0.0)]  # fmt: skip
    want = [ErrorCode.UNKNOWN_MESSAGE, ErrorCode.UNSUPPORTED, ErrorCode.UNSUPPORTED, ErrorCode.BAD_ARGUMENT,
            ErrorCode.BAD_ARGUMENT, ErrorCode.BAD_ARGUMENT, ErrorCode.BAD_ARGUMENT, ErrorCode.BAD_ARGUMENT,
            ErrorCode.TOO_LARGE]
    for data, code in zip(cases, want, strict=True):
        client.send(data)
        with pytest.raises(ServerError) as e:
            client._want(codec.Reply.OKAY)
        assert e.value.code == code, e.value.message
        assert client.echo(b"still here") == b"still here"


def test_huge_array_request_is_refused_then_closed(server):
    s = _raw(server)
    s.sendall(codec.ulong(Msg.GET_ELEVATIONS) + codec.ulong(10**9))
    code, ecode = struct.unpack(">II", s.recv(8))
    assert code == codec.Reply.ERROR and ecode == ErrorCode.TOO_LARGE
    s.close()


def test_two_clients_at_once_and_a_client_leaving_mid_image(server):
    ref = {}
    for name, x in (("a", -50.0), ("b", 60.0)):
        with Client("127.0.0.1", server.port) as c:
            c.set_viewpoint_by_degrees(x, 0.0, 800.0, 0.0, -80.0, 0.0)
            ref[name] = c.get_range_image(0.0, 1 / 2000)
    got, errors = {}, []

    def run(name, x):
        try:
            with Client("127.0.0.1", server.port) as c:
                c.set_viewpoint_by_degrees(x, 0.0, 800.0, 0.0, -80.0, 0.0)
                got[name] = [c.get_range_image(0.0, 1 / 2000) for _ in range(3)] + [c.get_image()]
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    quitter = _raw(server)
    quitter.sendall(codec.ulong(Msg.GET_IMAGE))
    quitter.close()  # gone before the reply
    halfway = _raw(server)
    halfway.sendall(codec.ulong(Msg.GET_IMAGE) + codec.ulong(Msg.GET_IMAGE))
    assert len(halfway.recv(10)) > 0
    halfway.close()  # gone in the middle of the replies (unread data: a reset)
    threads = [threading.Thread(target=run, args=a) for a in (("a", -50.0), ("b", 60.0))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors
    for name in "ab":
        assert got[name][:3] == [ref[name]] * 3 and read_pgm(got[name][3]).shape == (24, 32)


def test_fuzzed_connections_do_not_hurt_the_server(server, caplog):
    rng = np.random.default_rng(7)
    known = [int(m) for m in Msg if m not in (Msg.QUIT,)]
    caplog.set_level(logging.INFO, logger="lunarsim.server")
    for i in range(40):
        s = socket.create_connection(("127.0.0.1", server.port), timeout=30)
        chunks = [] if i % 5 == 0 else [codec.ulong(codec.VERSION_KNOWN)]
        for _ in range(int(rng.integers(1, 6))):
            head = int(rng.choice(known)) if rng.random() < 0.8 else int(rng.integers(0, 2**32))
            chunks.append(codec.ulong(head) + rng.integers(0, 256, int(rng.integers(0, 64)), dtype=np.uint8).tobytes())
        try:
            s.sendall(b"".join(chunks))
            s.shutdown(socket.SHUT_WR)  # the server sees the end of the stream
            while s.recv(65536):  # until the server closes
                pass
        except OSError:  # it may close first (a refused handshake, an unknown size)
            pass
        s.close()
    with Client("127.0.0.1", server.port) as c:
        assert c.echo(b"ok") == b"ok"
        assert read_pgm(c.get_image()).shape == (24, 32)
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


def test_session_fuzz_every_stream_gets_well_formed_replies(server, caplog):
    """Random request streams straight into a Session (no sockets): it never raises, logs no
    error, and its output parses as a sequence of replies."""
    from lunarsim.server.server import Session

    rng = np.random.default_rng(11)
    known = [int(m) for m in Msg if m not in (Msg.QUIT, Msg.GOODBYE)]
    caplog.set_level(logging.WARNING, logger="lunarsim.server")
    for _ in range(150):
        parts = [codec.ulong(codec.VERSION_KNOWN)]
        for _ in range(int(rng.integers(1, 8))):
            m = int(rng.choice(known)) if rng.random() < 0.85 else int(rng.integers(0, 2**32))
            body = rng.integers(0, 256, int(rng.integers(0, 80)), dtype=np.uint8).tobytes()
            if m in codec.FIXED_LAYOUT and rng.random() < 0.5:  # well-formed with random values
                layout = codec.FIXED_LAYOUT[Msg(m)]
                vals = [int(rng.integers(0, 3)) if c in "ub" else float(rng.normal(0, 10 ** rng.uniform(0, 4)))
                        for c in layout]  # fmt: skip
                body = codec.encode_request(Msg(m), *vals)[4:]
            parts.append(codec.ulong(m) + body)
        out: list[bytes] = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # e.g. a Sun below the horizon
            Session(server.service, codec.bytes_reader(b"".join(parts)), out.append).run()
        replies = [struct.unpack(">I", r[:4])[0] for r in out]
        assert replies[0] == codec.Reply.OKAY and all(r in set(codec.Reply) for r in replies)
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


# --------------------------------------------------------------------------- compatibility


FLIGHT = """# PANGU flight file: start X Y Z yaw pitch roll (degrees)
start 0 0 900 0 -90 0
start 40 -30 700 45 -60 5
start -60 80 600 200 -45 -10
"""


def test_flight_file_matches_the_pipeline_byte_for_byte(server, scenario, tmp_path):
    """A flight file through the server equals Renderer + Sensor + ground truth run directly on
    the terrain the server builds (scenario_terrain, fit="around"), frame for frame (the
    sensor's shot noise is seeded by the frame index; read noise, dark current and fixed
    pattern are off). The range scale is a power of two: GetRangeImage carries
    single-precision floats."""
    from lunarsim.datasets.trajio import read_pangu_flight
    from lunarsim.render.output import scenario_terrain
    from lunarsim.render.renderer import Renderer
    from lunarsim.render.sensor import Sensor

    lock = server.service.lock  # Mitsuba scenes are not used from two threads at once
    with lock:
        _, _, patch = scenario_terrain(scenario, fit="around")  # the server's terrain
        renderer = Renderer(scenario, patch)
    sensor = Sensor.from_camera(scenario.camera, seed=scenario.seed)
    max_dn = scenario.camera.sensor.max_dn
    flight = tmp_path / "bench.fli"
    flight.write_text(FLIGHT, encoding="utf-8")
    positions, angles = read_pangu_flight(flight)
    with Client("127.0.0.1", server.port) as c:
        replies = list(fly(c, flight, offset_m=300.0, scale_per_m=1 / 1024))
        assert len(replies) == 3
        for k, ((img, rng), p, a) in enumerate(zip(replies, positions, angles, strict=True)):
            pose = conv.pose_from_euler(p, *np.radians(a))
            with lock:
                dn = sensor.capture(renderer.render(pose, frame=k), frame_index=k).dn
                gt = renderer.ground_truth(pose).range_m
            assert img == encode_image(dn, max_dn, "pgm")
            assert rng == encode_image(range_levels(gt, 300.0, 1 / 1024), 65535, "pgm")
            assert np.isfinite(gt).mean() > 0.9


def test_first_image_equals_lunarsim_render(server, scenario, tmp_path):
    """A fresh connection starts at the scenario's ``camera.view`` pose: its first image is
    frame 0 of ``lunarsim render`` (on the server's terrain, fitted to every direction from
    the camera) through the sensor, its range image that frame's range_m."""
    import OpenEXR

    from lunarsim.render.output import render_scenario
    from lunarsim.render.sensor import Sensor

    with server.service.lock:  # Mitsuba scenes are not used from two threads at once
        render_scenario(scenario, tmp_path, fit="around")  # on the server's terrain
    with OpenEXR.File(str(tmp_path / "frame_0000.exr")) as f:
        ch = f.channels()
        radiance, range_m = ch["radiance"].pixels, ch["range_m"].pixels
    dn = Sensor.from_camera(scenario.camera, seed=scenario.seed).capture(radiance, frame_index=0).dn
    with Client("127.0.0.1", server.port) as c:
        assert c.get_image() == encode_image(dn, scenario.camera.sensor.max_dn, "pgm")
        assert c.get_range_image(800.0, 1 / 512) == encode_image(range_levels(range_m, 800.0, 1 / 512), 65535, "pgm")


def test_cli_serve_bad_input_exits_2(tmp_path, capsys):
    from lunarsim.cli import main

    assert main(["serve", "nope.yaml"]) == 2
    assert "nope.yaml" in capsys.readouterr().err
    cfg = tmp_path / "s.yaml"
    cfg.write_text("seed: 1\n", encoding="utf-8")
    assert main(["serve", str(cfg), "--port", "70000"]) == 2
    assert "--port" in capsys.readouterr().err
    with socket.socket() as busy:  # a taken port is refused before the scene is built
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        assert main(["serve", str(cfg), "--port", str(busy.getsockname()[1])]) == 2
        err = capsys.readouterr().err
        assert "cannot listen" in err and "Traceback" not in err


def test_cli_serve_runs_logs_and_quits(tmp_path, caplog):
    """``lunarsim serve`` binds loopback, logs each request, and Quit (27) stops it."""
    import time

    from lunarsim.cli import main

    cfg = tmp_path / "s.yaml"
    cfg.write_text("seed: 5\n", encoding="utf-8")
    caplog.set_level(logging.INFO, logger="lunarsim.server")
    rc = []
    th = threading.Thread(target=lambda: rc.append(main(["serve", str(cfg), "--port", "0",
                                                          *[a for s in SETS[1:] for a in ("--set", s)]])))
    th.start()
    port, t0 = None, time.monotonic()
    while port is None and time.monotonic() - t0 < 120 and th.is_alive():
        for r in caplog.records:
            if "PANGU protocol on" in r.getMessage():
                host, port = r.getMessage().split(" on ", 1)[1].split(" ")[0].split(":")
        time.sleep(0.05)
    assert port is not None and host == "127.0.0.1"
    c = Client("127.0.0.1", int(port))
    assert read_pgm(c.get_image()).shape == (24, 32)
    c.quit()
    th.join(30)
    assert rc == [0]
    assert any("GET_IMAGE -> IMAGE" in r.getMessage() for r in caplog.records)
