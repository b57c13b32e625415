"""geo benchmarks: vectorised to_cells / cell_centers of 10^6 points, polygon containment,
camera pixel -> ground, and the scalar calls the service makes per message.

    python bench/bench_geo.py               # the figures in docs/BENCHMARKS.md
    python bench/bench_geo.py --points 100000 --repeats 3   # a quicker run

Each figure is the best (minimum) wall time of ``--repeats`` runs after one warm-up run,
then the median wall time and the best CPU time of this process: the machine is shared,
so the best run and the CPU time are the closest to the uncontended cost and the median
shows the contention. One thread (PROJ and numpy do not
thread these calls). The load average at the start is printed too. Points are uniform over a 2 km x 2 km
grid of 10 m cells (200 x 200, rotated 30 degrees) at Amatrice, with 10 % off the grid.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pyproj  # noqa: E402

from geo import Camera, CoverageGrid, MissionArea, Pose  # noqa: E402
from geo.mission import load_mission  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "missions" / "amatrice.toml"


def timed(fn: Callable[[], object], repeats: int) -> tuple[float, float, float]:
    """(best wall, median wall, best CPU) seconds of ``repeats`` calls after a warm-up."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return min(wall), statistics.median(wall), min(cpu)


def ms(t: tuple[float, float, float]) -> str:
    return f"{t[0] * 1e3:7.1f} ms [median {t[1] * 1e3:6.1f}, CPU {t[2] * 1e3:6.1f}]"


def us(t: tuple[float, float, float], k: int) -> str:
    return f"{t[0] / k * 1e6:6.1f} us per call [median {t[1] / k * 1e6:6.1f}, CPU {t[2] / k * 1e6:6.1f}]"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    n, reps = args.points, args.repeats
    print(
        f"{platform.machine()} {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"numpy {np.__version__}, pyproj {pyproj.__version__} (PROJ {pyproj.proj_version_str}); "
        f"load average {os.getloadavg()[0]:.1f}"
    )

    grid = CoverageGrid.from_origin(42.62, 13.28, 200, 200, 10.0, rotation_deg=30.0)
    rng = np.random.default_rng(0)
    side = 2000.0 / np.sqrt(0.9)  # a square 10 % larger in area than the grid, centred on it
    lats, lons = grid.from_grid_xy(
        1000.0 + rng.uniform(-side / 2, side / 2, n), 1000.0 + rng.uniform(-side / 2, side / 2, n)
    )
    rows, cols, inside = grid.to_cells(lats, lons)
    print(f"\n== grid 200 x 200 x 10 m, {n:,} points ({inside.mean():.0%} on the grid) ==")

    t = timed(lambda: grid.to_cells(lats, lons), reps)
    print(
        f"  to_cells        {ms(t)}   {n / t[0] / 1e6:5.2f} M points/s   (aim: < 500 ms for 10^6)"
    )
    r, c = rows[inside], cols[inside]
    t = timed(lambda: grid.cell_centers(r, c), reps)
    print(f"  cell_centers    {ms(t)}   {r.size / t[0] / 1e6:5.2f} M cells/s   ({r.size:,} cells)")
    t = timed(lambda: grid.to_local(lats, lons), reps)
    print(f"  to_local        {ms(t)}   {n / t[0] / 1e6:5.2f} M points/s   (the projection alone)")

    one = (float(lats[0]), float(lons[0]))
    k = 2000
    print(
        f"  to_cell (scalar)      {us(timed(lambda: [grid.to_cell(*one) for _ in range(k)], 5), k)}"
    )
    print(
        f"  cell_center (scalar)  {us(timed(lambda: [grid.cell_center(10, 10) for _ in range(k)], 5), k)}"
    )

    mission = load_mission(EXAMPLE)
    area: MissionArea = mission.area
    m = min(n, 200_000)
    print(
        f"\n== mission area (example, {sum(len(x) for x in area.include)} vertices), {m:,} points =="
    )
    t = timed(lambda: area.contains_points(lats[:m], lons[:m]), reps)
    print(f"  contains_points {ms(t)}   {m / t[0] / 1e6:5.2f} M points/s")
    print(
        f"  load_mission (validate + build the 10 x 10 grid) {ms(timed(lambda: load_mission(EXAMPLE), 5))}"
    )

    cam = Camera.from_fov(640, 480, 70.0)
    cal = Camera.from_calibration(
        [[610, 0, 322.5], [0, 605, 236], [0, 0, 1]],
        [-0.21, 0.05, 0.0012, -0.0008, -0.004],
        640,
        480,
    )
    pose = Pose(42.6294, 13.2893, 30.0, 0.05, -0.03, 1.1)
    u, v = np.meshgrid(np.arange(640.0), np.arange(480.0))
    print(f"\n== camera 640 x 480, every pixel ({u.size:,}) ==")
    for name, cm in (("ideal", cam), ("distorted", cal)):
        t = timed(
            lambda cm=cm: cm.pixels_to_offsets(u, v, pose.roll, pose.pitch, pose.yaw, pose.height),
            reps,
        )
        print(f"  pixels_to_offsets ({name:9s}) {ms(t)}")
    t = timed(lambda: cam.pixels_to_ground(u, v, pose), reps)
    print(f"  pixels_to_ground  (ideal)     {ms(t)}   (offsets + geodesic to lat/lon)")
    print(
        f"  pixel_to_ground (scalar, per track)  {us(timed(lambda: [cam.pixel_to_ground(320.0, 240.0, pose) for _ in range(k)], 5), k)}"
    )
    print(
        f"  footprint (scalar)                   {us(timed(lambda: [cam.footprint(pose) for _ in range(200)], 5), 200)}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
