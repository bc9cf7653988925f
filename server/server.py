"""The PANGU-protocol TCP server (``lunarsim serve``).

One thread per connection (:class:`socketserver.ThreadingTCPServer`); each connection has its
own :class:`~lunarsim.server.service.View` (pose, field of view, Sun), all share one
:class:`~lunarsim.server.service.SceneService` whose renders are serialised by its lock.

Robustness: every request is decoded by :mod:`lunarsim.server.codec`; anything it refuses,
and any bad value the pipeline refuses, gets the protocol's Error reply and the connection
goes on. A message number we do not know carries a body of unknown length, so the stream
cannot be resynchronised: the server answers Error and keeps reading (the body's bytes then
read as further, probably unknown, messages, each answered with Error). A refused array size
whose payload is small enough is read and discarded; a larger one ends the connection after
the Error reply. A client that disconnects, even mid-reply, ends only its own connection.
Each request is logged (peer, message, seconds, reply).
"""

from __future__ import annotations

import logging
import math
import socket
import socketserver
import struct
import threading
import time
from collections.abc import Callable

import numpy as np

from lunarsim.errors import ConfigError, InputError

from . import codec, lidar
from . import conventions as conv
from .codec import ErrorCode, Msg, ProtocolError, Request, Truncated
from .service import SceneService, View

log = logging.getLogger(__name__)

#: Seconds a connection may stay silent before it is closed.
IDLE_TIMEOUT_S = 600.0

#: Messages answered with the Error reply "not supported" (their request is read in full).
UNSUPPORTED = frozenset({
    Msg.GET_VIEWPOINT_BY_FRAME, Msg.GET_LIDAR_MEASUREMENT, Msg.GET_RADAR_RESPONSE,
    Msg.GET_JOINTS, Msg.GET_JOINT_CONFIG,
    Msg.SET_AMBIENT_LIGHT, Msg.SET_SUN_COLOUR, Msg.SET_SKY_TYPE, Msg.SET_OBJECT_POSITION_ATTITUDE,
    Msg.SET_STAR_QUATERNION, Msg.SET_STAR_MAGNITUDES, Msg.SET_SECONDARY_BY_DEGREES,
    Msg.SET_GLOBAL_TIME, Msg.SET_OBJECT_VIEW, Msg.SET_SECONDARY_BY_RADIANS, Msg.SET_SKY_RGB,
    Msg.SET_SKY_CIE, Msg.SET_ATMOSPHERE_TAU, Msg.SET_GLOBAL_FOG_MODE, Msg.SET_GLOBAL_FOG_PROPERTIES,
    Msg.SET_ATMOSPHERE_MODE, Msg.BIND_LIGHT_TO_CAMERA, Msg.CONFIGURE_LIGHT_BY_DEGREES,
    Msg.CONFIGURE_LIGHT_BY_RADIANS, Msg.SET_LIGHT_POSITION_DIRECTION, Msg.SET_CORNER_CUBE_ATTITUDE,
})  # fmt: skip


class Session:
    """One client connection: handshake, then requests until Goodbye or disconnect."""

    def __init__(self, service: SceneService, read: Callable[[int], bytes], write: Callable[[bytes], None],
                 *, peer: str = "?", on_quit: Callable[[], None] | None = None):
        self.service = service
        self.read = read
        self.write = write
        self.peer = peer
        self.on_quit = on_quit
        self.view: View = service.new_view()

    def run(self) -> None:
        try:
            if not self._handshake():
                return
            while self._one():
                pass
        except (Truncated, ConnectionError, TimeoutError, OSError) as e:
            log.info("%s: connection ended (%s)", self.peer, type(e).__name__)
        except Exception as e:  # never a traceback on a client's account (-v -v: with it)
            log.error("%s: connection dropped after %s: %s", self.peer, type(e).__name__, e,
                      exc_info=log.isEnabledFor(logging.DEBUG))  # fmt: skip

    def _handshake(self) -> bool:
        (version,) = struct.unpack(">I", self.read(4))
        if not codec.VERSION_MIN <= version <= codec.VERSION_MAX:
            self.write(codec.error(ErrorCode.BAD_VERSION, f"protocol version 0x{version:x} not supported: "
                                   f"0x{codec.VERSION_MIN:x} to 0x{codec.VERSION_MAX:x}"))  # fmt: skip
            log.info("%s: refused protocol version 0x%x", self.peer, version)
            return False
        self.write(codec.okay())
        log.info("%s: protocol version 0x%x", self.peer, version)
        if version > codec.VERSION_KNOWN:
            log.warning("%s: protocol version 0x%x is newer than 0x%x: its newer messages will be refused",
                        self.peer, version, codec.VERSION_KNOWN)  # fmt: skip
        return True

    def _one(self) -> bool:
        """Serve one request; False when the connection is to end."""
        t0 = time.perf_counter()
        try:
            req = codec.read_request(self.read)
        except ProtocolError as e:
            self.write(codec.error(e.code, e.message))
            log.info("%s: refused request: %s", self.peer, e.message)
            if e.drain is None:
                return False
            if e.drain:
                self.read(e.drain)
            return True
        if req.msg is Msg.GOODBYE:
            log.info("%s: GOODBYE", self.peer)
            return False
        why = ""
        try:
            reply = self.dispatch(req)
        except ProtocolError as e:
            reply, why = codec.error(e.code, e.message), e.message
        except (InputError, ConfigError) as e:
            reply, why = codec.error(ErrorCode.BAD_ARGUMENT, f"{req.name}: {e}"), str(e)
        except MemoryError:
            reply, why = codec.error(ErrorCode.TOO_LARGE, f"{req.name}: out of memory"), "out of memory"
        except Exception as e:  # the server must answer every request, whatever the pipeline does
            log.error("%s: %s failed: %s: %s", self.peer, req.name, type(e).__name__, e,
                      exc_info=log.isEnabledFor(logging.DEBUG))  # fmt: skip
            why = f"internal error ({type(e).__name__}: {e})"
            reply = codec.error(ErrorCode.INTERNAL, f"{req.name}: {why}")
        self.write(reply)
        kind = codec.Reply(struct.unpack(">I", reply[:4])[0]).name
        log.info("%s: %s -> %s, %d bytes, %.3f s%s", self.peer, req.name, kind, len(reply),
                 time.perf_counter() - t0, f" ({why})" if why else "")  # fmt: skip
        if req.msg is Msg.QUIT and self.on_quit is not None:
            self.on_quit()
            return False
        return True

    # ------------------------------------------------------------------ dispatch

    def dispatch(self, req: Request) -> bytes:
        m, a, svc, view = req.msg, req.args, self.service, self.view
        if m in UNSUPPORTED:
            raise ProtocolError(ErrorCode.UNSUPPORTED, f"{m.name} ({int(m)}) is not supported by lunarsim")
        if m is Msg.ECHO:
            return codec.echo_reply(req.data or b"")
        if m is Msg.QUIT:
            return codec.okay()
        if m is Msg.GET_IMAGE:
            return codec.image(svc.image(view))
        if m in _SET_POSE or m in _GET_POSE:
            view.pose = _pose(m, a)
            return codec.okay() if m in _SET_POSE else codec.image(svc.image(view))
        if m is Msg.GET_VIEWPOINT_BY_CAMERA:
            return codec.image(svc.image(view) if a[0] == 0 else b"")
        if m is Msg.GET_RANGE_TEXTURE:
            return codec.image(svc.range_texture())
        if m is Msg.GET_RANGE_IMAGE:
            return codec.image(svc.range_image(view, a[0], a[1]))
        if m in (Msg.SET_FIELD_OF_VIEW_BY_DEGREES, Msg.SET_FIELD_OF_VIEW_BY_RADIANS):
            fov = math.radians(a[0]) if m is Msg.SET_FIELD_OF_VIEW_BY_DEGREES else a[0]
            aspect = view.fy / view.fx
            fx = conv.focal_from_fov(svc.width, fov)
            _check_aspect(svc, fx, aspect)
            view.fx, view.fy = fx, fx * aspect
            return codec.okay()
        if m is Msg.SET_ASPECT_RATIO:
            _check_aspect(svc, view.fx, a[0])
            view.fy = view.fx * a[0]
            return codec.okay()
        if m in (Msg.SET_SUN_BY_DEGREES, Msg.SET_SUN_BY_RADIANS):
            r, az, el = a if m is Msg.SET_SUN_BY_RADIANS else (a[0], math.radians(a[1]), math.radians(a[2]))
            conv.sun_from_pangu(r, az, el)  # validates
            view.sun = (float(r), float(az), float(el))
            return codec.okay()
        if m is Msg.SELECT_CAMERA:
            if a[0] != 0:
                raise ProtocolError(ErrorCode.BAD_ARGUMENT, f"SELECT_CAMERA: camera {a[0]}: lunarsim serves camera 0 only")
            return codec.okay()
        if m is Msg.GET_CAMERA_PROPERTIES:
            if a[0] != 0:
                return codec.no_camera_properties()
            cam = svc.camera(view)
            return codec.camera_properties(cam.width, cam.height, cam.fov_x, cam.fov_y, view.pose.position_site,
                                           conv.quaternion_of_pose(view.pose))  # fmt: skip
        if m is Msg.SET_LIDAR_PARAMETERS:
            view.extra["lidar"] = lidar.LidarParameters.from_request(a)
            return codec.okay()
        if m in (Msg.GET_LIDAR_MEASUREMENT_S, Msg.GET_LIDAR_MEASUREMENT_D):
            return lidar.measurement(svc, view, view.extra.get("lidar"), a)
        if m is Msg.GET_VIEW_AS_DEM:
            return lidar.view_as_dem(svc, view, a)
        if m is Msg.GET_TIME_TAG:
            t = view.last_image_unix_s
            return codec.double_reply(0.0 if t is None else t * 1e6, t is not None)
        return self._geometry(req)

    def _geometry(self, req: Request) -> bytes:
        """Ray-cast queries (elevations, points, LIDAR pulse, surface patch)."""
        m, a, svc, view = req.msg, req.args, self.service, self.view
        down = np.array([0.0, 0.0, -1.0])
        if m is Msg.GET_ELEVATION:
            hit, t, _ = svc.cast(view, view.pose.position_site, down)
            return codec.float_reply(t[0] if hit[0] else 0.0, bool(hit[0]))
        if m is Msg.GET_ELEVATIONS:
            p = req.array.astype(np.float64)
            hit, t, _ = svc.cast(view, p, np.broadcast_to(down, p.shape))
            return codec.float_array(np.where(hit, t, 0.0), hit)
        if m in (Msg.GET_SURFACE_ELEVATION, Msg.GET_SURFACE_ELEVATIONS, Msg.GET_SURFACE_PATCH):
            xy = _surface_xy(m, a, req.array)
            z = _surface_heights(svc, view, xy)
            ok = np.isfinite(z)
            if m is Msg.GET_SURFACE_ELEVATION:
                return codec.float_reply(z[0] if ok[0] else 0.0, bool(ok[0]))
            return codec.float_array(np.where(ok, z, 0.0), ok)
        if m in (Msg.LOOKUP_POINT, Msg.LOOKUP_POINTS):
            xy = np.array([a], dtype=np.float64) if m is Msg.LOOKUP_POINT else req.array.astype(np.float64)
            cam = svc.camera(view)
            o, d = cam.rays(conv.lookup_pixels(xy, cam.width, cam.height), view.pose)
            return self._points(m is Msg.LOOKUP_POINT, o, d)
        if m in (Msg.GET_POINT, Msg.GET_POINTS):
            d = np.array([a], dtype=np.float64) if m is Msg.GET_POINT else req.array.astype(np.float64)
            o = np.broadcast_to(view.pose.position_site, d.shape)
            return self._points(m is Msg.GET_POINT, o, d)
        if m is Msg.GET_LIDAR_PULSE_RESULT:
            hit, t, n = svc.cast(view, np.array(a[:3]), np.array(a[3:]))
            if not hit[0]:
                return codec.lidar_pulse_result(-1.0, 0.0)
            d = np.asarray(a[3:], dtype=np.float64)
            return codec.lidar_pulse_result(t[0], abs(float(n[0] @ d)) / float(np.linalg.norm(d)))
        raise ProtocolError(ErrorCode.UNSUPPORTED, f"{m.name} ({int(m)}) is not supported by lunarsim")

    def _points(self, single: bool, o, d) -> bytes:
        hit, t, _ = self.service.cast(self.view, o, d)
        dn = np.asarray(d, dtype=np.float64) / np.linalg.norm(d, axis=1, keepdims=True)
        p = np.asarray(o, dtype=np.float64) + np.where(hit, t, 0.0)[:, None] * dn
        if single:
            return codec.point_reply(p[0], bool(hit[0]))
        return codec.point_array(p, hit)


_SET_POSE = {Msg.SET_VIEWPOINT_BY_DEGREES_S, Msg.SET_VIEWPOINT_BY_DEGREES_D, Msg.SET_VIEWPOINT_BY_RADIANS,
             Msg.SET_VIEWPOINT_BY_QUATERNION_S, Msg.SET_VIEWPOINT_BY_QUATERNION_D}  # fmt: skip
_GET_POSE = {Msg.GET_VIEWPOINT_BY_DEGREES_S, Msg.GET_VIEWPOINT_BY_DEGREES_D, Msg.GET_VIEWPOINT_BY_RADIANS,
             Msg.GET_VIEWPOINT_BY_QUATERNION_S, Msg.GET_VIEWPOINT_BY_QUATERNION_D}  # fmt: skip
_DEGREES = {Msg.SET_VIEWPOINT_BY_DEGREES_S, Msg.SET_VIEWPOINT_BY_DEGREES_D,
            Msg.GET_VIEWPOINT_BY_DEGREES_S, Msg.GET_VIEWPOINT_BY_DEGREES_D}  # fmt: skip


def _pose(m: Msg, a: tuple):
    if len(a) == 7:
        return conv.pose_from_quaternion(a[:3], a[3:])
    ang = np.radians(a[3:]) if m in _DEGREES else np.asarray(a[3:])
    return conv.pose_from_euler(a[:3], *ang)


def _check_aspect(svc: SceneService, fx: float, aspect: float) -> None:
    fy = fx * aspect
    if not (math.isfinite(aspect) and aspect > 0 and 2 * math.atan(0.5 * svc.height / fy) < math.pi * 179 / 180):
        raise ProtocolError(ErrorCode.BAD_ARGUMENT, f"aspect ratio {aspect!r}: expected a number > 0 that keeps "
                            "the vertical field of view below 179 deg")  # fmt: skip


def _surface_xy(m: Msg, a: tuple, array) -> np.ndarray:
    if m is Msg.GET_SURFACE_ELEVATION:
        return np.array([a[1:3]], dtype=np.float64)
    if m is Msg.GET_SURFACE_ELEVATIONS:
        return array.astype(np.float64)
    _, cx, cy, nx, ny, d, theta = a
    if nx * ny > codec.MAX_ELEMENTS:
        raise ProtocolError(ErrorCode.TOO_LARGE, f"GET_SURFACE_PATCH: {nx} x {ny} samples: at most "
                            f"{codec.MAX_ELEMENTS} in all")  # fmt: skip
    if not (math.isfinite(d) and d > 0 and math.isfinite(theta) and math.isfinite(cx) and math.isfinite(cy)):
        raise ProtocolError(ErrorCode.BAD_ARGUMENT, "GET_SURFACE_PATCH: expected finite centre and angle, spacing > 0")
    i, j = np.meshgrid(np.arange(nx) - (nx - 1) / 2, np.arange(ny) - (ny - 1) / 2)
    u, v = i.ravel() * d, j.ravel() * d
    c, s = math.cos(theta), math.sin(theta)
    return np.column_stack([cx + c * u - s * v, cy + s * u + c * v])


def _surface_heights(svc: SceneService, view: View, xy: np.ndarray) -> np.ndarray:
    """Site z of the rendered terrain under site (x, y) points (NaN: no terrain there)."""
    if not np.all(np.isfinite(xy)):
        raise ProtocolError(ErrorCode.BAD_ARGUMENT, "surface positions: expected finite numbers")
    o = np.column_stack([xy, np.full(len(xy), svc.top_z)])
    hit, t, _ = svc.cast(view, o, np.broadcast_to([0.0, 0.0, -1.0], o.shape))
    return np.where(hit, svc.top_z - t, np.nan)


# --------------------------------------------------------------------------- TCP


class _Handler(socketserver.BaseRequestHandler):
    def handle(self) -> None:
        sock: socket.socket = self.request
        sock.settimeout(IDLE_TIMEOUT_S)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        peer = f"{self.client_address[0]}:{self.client_address[1]}"

        def read(n: int) -> bytes:
            chunks, left = [], n
            while left:
                b = sock.recv(min(left, 1 << 20))
                if not b:
                    raise Truncated(f"peer closed with {left} of {n} bytes unread")
                chunks.append(b)
                left -= len(b)
            return b"".join(chunks)

        srv: PanguServer = self.server  # type: ignore[assignment]
        log.info("%s: connected", peer)
        Session(srv.service, read, sock.sendall, peer=peer, on_quit=srv.request_quit).run()
        log.info("%s: closed", peer)


class PanguServer(socketserver.ThreadingTCPServer):
    """TCP server speaking the PANGU protocol for one :class:`SceneService`."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, service: SceneService | None, host: str = "127.0.0.1", port: int = 10363):
        self.service = service  # may be set after binding; connections wait in the backlog
        super().__init__((host, port), _Handler)

    @property
    def port(self) -> int:
        return self.server_address[1]

    def request_quit(self) -> None:
        """Quit (27): stop serving (from a handler thread; shutdown must not run in serve_forever's)."""
        threading.Thread(target=self.shutdown, daemon=True).start()


def serve(scenario, *, host: str = "127.0.0.1", port: int = 10363, image_format: str = "pgm",
          ready: Callable[[PanguServer], None] | None = None) -> None:
    """Bind, build the scene, then serve PANGU clients until Quit or Ctrl-C."""
    try:
        srv = PanguServer(None, host, port)
    except OSError as e:
        raise InputError(f"--host {host} --port {port}: cannot listen ({e.strerror or e})") from None
    with srv:
        service = srv.service = SceneService(scenario, image_format=image_format)
        log.warning("lunarsim serve: PANGU protocol on %s:%d (scene built in %.2f s)", host, srv.port,
                    service.build_s)  # fmt: skip
        if ready is not None:
            ready(srv)
        srv.serve_forever(poll_interval=0.2)
