"""``lunarsim serve`` benchmark: get-image over loopback against the renderer's own frame time.

Measures, for one scenario (default: the built-in defaults at ``--size`` pixels square):

* ``scene_build_s``  terrain + Mitsuba scene build of the server (its start-up);
* ``first_image_s``  from the start of the server's scene build to the first image received
  by a client (start-up + first frame, kernels compiled on the way);
* ``render_s``       median of ``Renderer.render`` alone (warm, same pose, in-process);
* ``get_image_s``    median of GetImage round trips (warm): render + sensor + PGM + TCP;
* ``overhead``       get_image_s / render_s - 1 (issue 15 asks <= 10 % at 1024^2);
* ``new_sun_get_image_s``  the first GetImage after SetSunByDegrees (a renderer is built).

Both timed loops run in the same process on the same renderer, interleaved, so machine load
affects them alike; ``uptime``'s load average is printed with the result. Usage::

    .venv/bin/python benchmarks/bench_server.py [--size 1024] [--spp 16] [--frames 3]
        [--set PATH=VALUE ...]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import threading
import time


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--set", dest="sets", action="append", default=[])
    a = ap.parse_args()

    from lunarsim.config import load_scenario
    from lunarsim.server.client import Client
    from lunarsim.server.server import PanguServer
    from lunarsim.server.service import SceneService

    sets = [f"camera.width_px={a.size}", f"camera.height_px={a.size}", f"render.spp={a.spp}", *a.sets]
    sc = load_scenario(None, sets)
    t0 = time.perf_counter()
    svc = SceneService(sc)
    srv = PanguServer(svc, "127.0.0.1", 0)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    c = Client("127.0.0.1", srv.port, timeout_s=3600)
    c.get_image()
    first = time.perf_counter() - t0
    r, _ = svc.renderer(svc.new_view())
    pose = svc.default_pose
    render_s, get_s = [], []
    for k in range(a.frames):
        with svc.lock:
            t = time.perf_counter()
            r.render(pose, frame=k)
            render_s.append(time.perf_counter() - t)
        t = time.perf_counter()
        c.get_image()
        get_s.append(time.perf_counter() - t)
    c.set_sun_by_degrees(1.495978707e11, 120.0, 25.0)  # a new Sun: a new renderer on the same terrain
    t = time.perf_counter()
    c.get_image()
    new_sun = time.perf_counter() - t
    c.close()
    srv.shutdown()
    rm, gm = statistics.median(render_s), statistics.median(get_s)
    print(json.dumps({
        "size": a.size, "spp": a.spp, "frames": a.frames, "scene_build_s": round(svc.build_s, 3),
        "first_image_s": round(first, 3), "render_s": round(rm, 4), "get_image_s": round(gm, 4),
        "overhead": round(gm / rm - 1.0, 4), "new_sun_get_image_s": round(new_sun, 3), "render_all_s": [round(x, 4) for x in render_s],
        "get_image_all_s": [round(x, 4) for x in get_s], "loadavg": os.getloadavg(), "cpus": os.cpu_count(),
    }, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
