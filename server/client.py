"""A Python client of the PANGU network protocol (the tests' client; works with PANGU too).

Usage::

    from lunarsim.server.client import Client

    with Client("127.0.0.1", 10363) as c:
        c.set_viewpoint_by_degrees(0.0, 0.0, 900.0, 0.0, -90.0, 0.0)
        pgm = c.get_image()

Angles, frames and units are PANGU's (see :mod:`lunarsim.server.conventions`). An Error
reply raises :class:`ServerError` (with the server's code and text); the connection stays
usable.
"""

from __future__ import annotations

import socket
import struct

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import codec
from .codec import Msg, Reply


class ServerError(Exception):
    """The server answered with an Error reply."""

    def __init__(self, code: int, message: str):
        super().__init__(f"error {code}: {message}")
        self.code = code
        self.message = message


class Client:
    """A connection to a PANGU-protocol server (handshake on construction)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 10363, *, timeout_s: float = 120.0,
                 version: int = codec.VERSION_KNOWN):
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.send(codec.ulong(version))
        self._want(Reply.OKAY)

    # ------------------------------------------------------------------ plumbing

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        try:
            self.send(codec.ulong(Msg.GOODBYE))
        except OSError:
            pass
        self.sock.close()

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def read(self, n: int) -> bytes:
        chunks, left = [], n
        while left:
            b = self.sock.recv(min(left, 1 << 20))
            if not b:
                raise ConnectionError(f"server closed the connection ({left} of {n} bytes unread)")
            chunks.append(b)
            left -= len(b)
        return b"".join(chunks)

    def _ulong(self) -> int:
        return struct.unpack(">I", self.read(4))[0]

    def _want(self, reply: Reply) -> None:
        code = self._ulong()
        if code == reply:
            return
        if code == Reply.ERROR:
            ecode = self._ulong()
            raise ServerError(ecode, codec.decode_string(self.read))
        raise ConnectionError(f"unexpected reply {code} (wanted {reply.name} = {int(reply)})")

    def request(self, msg: Msg, *args, reply: Reply = Reply.OKAY, array: ArrayLike | None = None,
                data: bytes | None = None) -> None:
        """Send a request and check the reply type (the body is left for the caller)."""
        self.send(codec.encode_request(msg, *args, array=array, data=data))
        self._want(reply)

    def _blob(self) -> bytes:
        return self.read(self._ulong())

    def _float(self) -> tuple[float, bool]:
        v = float(codec.decode_floats(self.read(4))[0])
        return v, self.read(1) != b"\0"

    def _records(self, k: int) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        n = self._ulong()
        raw = np.frombuffer(self.read(n * (4 * k + 1)), dtype=np.uint8).reshape(n, 4 * k + 1)
        vals = codec.decode_floats(raw[:, : 4 * k].tobytes()).reshape(n, k)
        return vals, raw[:, 4 * k] != 0

    # ------------------------------------------------------------------ images

    def get_image(self) -> bytes:
        self.request(Msg.GET_IMAGE, reply=Reply.IMAGE)
        return self._blob()

    def get_range_image(self, offset_m: float, scale_per_m: float) -> bytes:
        self.request(Msg.GET_RANGE_IMAGE, offset_m, scale_per_m, reply=Reply.IMAGE)
        return self._blob()

    def get_range_texture(self) -> bytes:
        self.request(Msg.GET_RANGE_TEXTURE, reply=Reply.IMAGE)
        return self._blob()

    def get_viewpoint_by_degrees_s(self, x, y, z, yaw, pitch, roll) -> bytes:
        self.request(Msg.GET_VIEWPOINT_BY_DEGREES_S, x, y, z, yaw, pitch, roll, reply=Reply.IMAGE)
        return self._blob()

    def get_viewpoint_by_degrees_d(self, x, y, z, yaw, pitch, roll) -> bytes:
        self.request(Msg.GET_VIEWPOINT_BY_DEGREES_D, x, y, z, yaw, pitch, roll, reply=Reply.IMAGE)
        return self._blob()

    def get_viewpoint_by_radians(self, x, y, z, yaw, pitch, roll) -> bytes:
        self.request(Msg.GET_VIEWPOINT_BY_RADIANS, x, y, z, yaw, pitch, roll, reply=Reply.IMAGE)
        return self._blob()

    def get_viewpoint_by_quaternion_s(self, x, y, z, q0, q1, q2, q3) -> bytes:
        self.request(Msg.GET_VIEWPOINT_BY_QUATERNION_S, x, y, z, q0, q1, q2, q3, reply=Reply.IMAGE)
        return self._blob()

    def get_viewpoint_by_quaternion_d(self, x, y, z, q0, q1, q2, q3) -> bytes:
        self.request(Msg.GET_VIEWPOINT_BY_QUATERNION_D, x, y, z, q0, q1, q2, q3, reply=Reply.IMAGE)
        return self._blob()

    def get_viewpoint_by_camera(self, cid: int) -> bytes:
        self.request(Msg.GET_VIEWPOINT_BY_CAMERA, cid, reply=Reply.IMAGE)
        return self._blob()

    # ------------------------------------------------------------------ configuration

    def set_viewpoint_by_degrees_s(self, x, y, z, yaw, pitch, roll) -> None:
        self.request(Msg.SET_VIEWPOINT_BY_DEGREES_S, x, y, z, yaw, pitch, roll)

    def set_viewpoint_by_degrees(self, x, y, z, yaw, pitch, roll) -> None:
        """SetViewpointByDegreesD (268)."""
        self.request(Msg.SET_VIEWPOINT_BY_DEGREES_D, x, y, z, yaw, pitch, roll)

    def set_viewpoint_by_radians(self, x, y, z, yaw, pitch, roll) -> None:
        self.request(Msg.SET_VIEWPOINT_BY_RADIANS, x, y, z, yaw, pitch, roll)

    def set_viewpoint_by_quaternion_s(self, x, y, z, q0, q1, q2, q3) -> None:
        self.request(Msg.SET_VIEWPOINT_BY_QUATERNION_S, x, y, z, q0, q1, q2, q3)

    def set_viewpoint_by_quaternion(self, x, y, z, q0, q1, q2, q3) -> None:
        """SetViewpointByQuaternionD (269)."""
        self.request(Msg.SET_VIEWPOINT_BY_QUATERNION_D, x, y, z, q0, q1, q2, q3)

    def set_sun_by_degrees(self, r, azimuth, elevation) -> None:
        self.request(Msg.SET_SUN_BY_DEGREES, r, azimuth, elevation)

    def set_sun_by_radians(self, r, azimuth, elevation) -> None:
        self.request(Msg.SET_SUN_BY_RADIANS, r, azimuth, elevation)

    def set_field_of_view_by_degrees(self, fov) -> None:
        self.request(Msg.SET_FIELD_OF_VIEW_BY_DEGREES, fov)

    def set_field_of_view_by_radians(self, fov) -> None:
        self.request(Msg.SET_FIELD_OF_VIEW_BY_RADIANS, fov)

    def set_aspect_ratio(self, ratio) -> None:
        self.request(Msg.SET_ASPECT_RATIO, ratio)

    def select_camera(self, cid: int) -> None:
        self.request(Msg.SELECT_CAMERA, cid)

    def quit(self) -> None:
        """Quit (27): the server stops after answering Okay."""
        self.request(Msg.QUIT)
        self.sock.close()

    # ------------------------------------------------------------------ queries

    def echo(self, data: bytes) -> bytes:
        self.request(Msg.ECHO, data=data, reply=Reply.ECHO_REPLY)
        return self._blob()

    def get_elevation(self) -> tuple[float, bool]:
        self.request(Msg.GET_ELEVATION, reply=Reply.FLOAT)
        return self._float()

    def get_elevations(self, positions: ArrayLike) -> tuple[NDArray, NDArray]:
        self.request(Msg.GET_ELEVATIONS, array=positions, reply=Reply.FLOAT_ARRAY)
        v, ok = self._records(1)
        return v[:, 0], ok

    def get_surface_elevation(self, x, y, *, boulders: bool = False) -> tuple[float, bool]:
        self.request(Msg.GET_SURFACE_ELEVATION, int(boulders), x, y, reply=Reply.FLOAT)
        return self._float()

    def get_surface_elevations(self, xy: ArrayLike, *, boulders: bool = False) -> tuple[NDArray, NDArray]:
        self.request(Msg.GET_SURFACE_ELEVATIONS, int(boulders), array=xy, reply=Reply.FLOAT_ARRAY)
        v, ok = self._records(1)
        return v[:, 0], ok

    def get_surface_patch(self, cx, cy, nx, ny, d, theta, *, boulders: bool = False) -> tuple[NDArray, NDArray]:
        self.request(Msg.GET_SURFACE_PATCH, int(boulders), cx, cy, nx, ny, d, theta, reply=Reply.FLOAT_ARRAY)
        v, ok = self._records(1)
        return v[:, 0].reshape(ny, nx), ok.reshape(ny, nx)

    def _point(self) -> tuple[NDArray, bool]:
        p = codec.decode_floats(self.read(12))
        return p, self.read(1) != b"\0"

    def lookup_point(self, x, y) -> tuple[NDArray, bool]:
        self.request(Msg.LOOKUP_POINT, x, y, reply=Reply.POINT_3D)
        return self._point()

    def lookup_points(self, xy: ArrayLike) -> tuple[NDArray, NDArray]:
        self.request(Msg.LOOKUP_POINTS, array=xy, reply=Reply.POINT_3D_ARRAY)
        return self._records(3)

    def get_point(self, dx, dy, dz) -> tuple[NDArray, bool]:
        self.request(Msg.GET_POINT, dx, dy, dz, reply=Reply.POINT_3D)
        return self._point()

    def get_points(self, dirs: ArrayLike) -> tuple[NDArray, NDArray]:
        self.request(Msg.GET_POINTS, array=dirs, reply=Reply.POINT_3D_ARRAY)
        return self._records(3)

    def get_lidar_pulse_result(self, x, y, z, dx, dy, dz) -> tuple[float, float]:
        self.request(Msg.GET_LIDAR_PULSE_RESULT, x, y, z, dx, dy, dz, reply=Reply.LIDAR_PULSE_RESULT)
        r, a = codec.decode_floats(self.read(8))
        return float(r), float(a)

    def set_lidar_parameters(self, fx, fy, nx, ny, tx, ty, n, m, t, fl, az, el, th, wx=0.0, wy=0.0, faz=0.0,
                             fel=0.0, toff=0.0, taz0=0.0, tel0=0.0) -> None:
        """SetLidarParameters (265): fields of view [deg], beams, sub-samples, scan type, flags..."""
        self.request(Msg.SET_LIDAR_PARAMETERS, fx, fy, nx, ny, tx, ty, n, m, t, fl, az, el, th, wx, wy, faz, fel,
                     toff, taz0, tel0, *([0] * 12))  # fmt: skip

    def get_lidar_measurement(self, x, y, z, q0, q1, q2, q3, motion=(0.0,) * 18, *, double: bool = True):
        """GetLidarMeasurementD (32) or S (34): (parameter words, (B, W N H M, 2) results)."""
        msg = Msg.GET_LIDAR_MEASUREMENT_D if double else Msg.GET_LIDAR_MEASUREMENT_S
        self.request(msg, x, y, z, q0, q1, q2, q3, *motion, reply=Reply.LIDAR_MEASUREMENT)
        words = self.read(32 * 4)
        data = codec.decode_floats(self.read(self._ulong()))
        fl = struct.unpack(">I", words[36:40])[0]
        blocks = bin(fl & 0xF).count("1")
        return words, data.reshape(blocks, -1, 2) if blocks else data

    def get_view_as_dem(self, cid, nx, ny, dx, dy, rd, *, boulders: bool = False) -> tuple[NDArray, NDArray]:
        self.request(Msg.GET_VIEW_AS_DEM, cid, int(boulders), nx, ny, dx, dy, rd, reply=Reply.FLOAT_ARRAY)
        v, ok = self._records(1)
        return v[:, 0].reshape(ny, nx), ok.reshape(ny, nx)

    def get_camera_properties(self, cid: int = 0) -> dict | None:
        """Width, height, fovs [rad], position and [q0..q3]; None for an unknown camera."""
        self.request(Msg.GET_CAMERA_PROPERTIES, cid, reply=Reply.CAMERA_PROPERTIES)
        body = self.read(self._ulong())
        if not body:
            return None
        w, h = struct.unpack(">II", body[:8])
        d = codec.decode_doubles(body[8:80])
        return {"width": w, "height": h, "hfov_rad": d[0], "vfov_rad": d[1], "position": d[2:5],
                "quaternion": d[5:9]}  # fmt: skip

    def get_time_tag(self) -> tuple[float, bool]:
        self.request(Msg.GET_TIME_TAG, reply=Reply.DOUBLE)
        v = float(codec.decode_doubles(self.read(8))[0])
        return v, self.read(1) != b"\0"


def fly(client: Client, flight_file, *, offset_m: float | None = None, scale_per_m: float | None = None):
    """Run a PANGU flight file (``start X Y Z yaw pitch roll`` lines, read by
    :func:`lunarsim.datasets.trajio.read_pangu_flight`) through a server, line by line.

    Yields (image bytes, range image bytes or None) per line: GetViewpointByDegreesD, then
    GetRangeImage(offset_m, scale_per_m) when both are given.
    """
    from lunarsim.datasets.trajio import read_pangu_flight

    positions, angles = read_pangu_flight(flight_file)
    for (x, y, z), (yaw, pitch, roll) in zip(positions, angles, strict=True):
        img = client.get_viewpoint_by_degrees_d(x, y, z, yaw, pitch, roll)
        rng = None if offset_m is None or scale_per_m is None else client.get_range_image(offset_m, scale_per_m)
        yield img, rng


def read_pgm(data: bytes) -> NDArray:
    """Decode a binary PGM (P5, 8 or 16 bit) into a (H, W) uint8/uint16 array."""
    parts = data.split(maxsplit=4)
    if len(parts) < 5 or parts[0] != b"P5":
        raise ValueError("not a binary PGM (P5)")
    w, h, maxval = int(parts[1]), int(parts[2]), int(parts[3])
    wide = maxval > 255
    body = data[len(data) - w * h * (1 + wide):]
    return np.frombuffer(body, dtype=">u2" if wide else np.uint8).reshape(h, w).astype(
        np.uint16 if wide else np.uint8)
