"""`swarm-companion harness camera`: a simulated drone camera as an MJPEG stream.

A drone flies over ``generate_scene(--seed)`` in real time (the flight of
sitl_harness.sequences) and its downward camera is served as MJPEG over HTTP until Ctrl-C;
point ``cv2.VideoCapture``, a browser, ``ffplay`` or ``swarm-companion run`` at the URL.
"""

from __future__ import annotations

import argparse

from swarm_companion.errors import UsageError


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=0, help="scene and flight seed (default 0)")
    parser.add_argument(
        "--mode",
        choices=["normal", "low_fps", "fast_turn"],
        default="normal",
        help="flight preset (default normal)",
    )
    parser.add_argument(
        "--fps", type=float, default=10.0, help="frames per second served (default 10)"
    )
    parser.add_argument(
        "--scene-size",
        default="200,200",
        help="EAST,NORTH extent of the scene in metres (default 200,200)",
    )
    parser.add_argument(
        "--altitude", type=float, default=40.0, help="metres above ground (default 40)"
    )
    parser.add_argument("--speed", type=float, default=8.0, help="cruise speed m/s (default 8)")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=0, help="TCP port (default: a free one)")
    parser.add_argument(
        "--duration", type=float, default=0.0, help="stop after this many seconds (default: Ctrl-C)"
    )


def run(args: argparse.Namespace) -> int:
    import math
    import time

    import numpy as np

    from geo import Pose
    from sitl_harness.camera import SimCamera, default_camera
    from sitl_harness.mjpeg import CameraFeed, MjpegServer
    from sitl_harness.scene import generate_scene
    from sitl_harness.sequences import MODES, flight_box, fly
    from swarm_companion.commands.harness_scene import pair

    if args.fps <= 0 or args.altitude <= 0 or args.speed < 0 or not 0 <= args.port <= 65535:
        raise UsageError(
            "--fps > 0, --altitude > 0, --speed >= 0 and a port in 0..65535 are required"
        )
    scene = generate_scene(args.seed, size_m=pair(args.scene_size, "--scene-size"))
    sim = SimCamera(scene, default_camera(), seed=args.seed + 1)
    preset = MODES[args.mode]
    flight = fly(
        np.random.default_rng([args.seed, 2]),
        None,
        flight_box(scene, sim, args.altitude),
        args.altitude,
        args.speed,
        preset["yaw_rate"],
        preset["leg_m"],
        math.radians(1.5),
        free_yaw=preset["free_yaw"],
    )
    t0 = time.monotonic()
    state = {"st": next(flight)}

    def pose_at():
        now = time.monotonic() - t0
        st = state["st"]
        while st.t < now:
            st = next(flight)
        state["st"] = st
        lat, lon = scene.to_latlon(st.east, st.north)
        return (
            Pose(float(lat), float(lon), st.height, st.roll, st.pitch, st.yaw),
            (st.vn, st.ve, 0.0),
            st.yaw_rate,
        )

    feed = CameraFeed(sim, pose_at, fps=args.fps).start()
    try:
        server = MjpegServer(feed.latest, port=args.port, host=args.host, fps=args.fps).start()
    except OSError as exc:
        feed.stop()
        raise UsageError(f"cannot listen on {args.host}:{args.port}: {exc}") from None
    print(
        f"camera of a drone over scene {args.seed}: {server.url} (snapshot: {server.snapshot_url}); "
        "Ctrl-C to stop",
        flush=True,
    )
    try:
        while args.duration <= 0 or time.monotonic() - t0 < args.duration:
            time.sleep(0.2)
    finally:
        server.stop()
        feed.stop()
    print(f"served {server.frames_sent} frames, rendered {feed.rendered}")
    return 0
