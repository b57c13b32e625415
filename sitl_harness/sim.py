"""The SITL-style swarm simulation (`swarm-companion sim`): the whole swarm on one machine.

It starts, on loopback:

* N mock ArduCopter autopilots (sitl_harness.autopilot, real MAVLink 2 over UDP), each
  writing a .tlog;
* one simulated downward camera per drone, rendered from the vehicle's true pose over a
  synthetic disaster scene and served as MJPEG over HTTP (the companion reads it with
  OpenCV VideoCapture, as it would a real camera);
* an MQTT broker (embedded: a real mosquitto when one is installed, else amqtt in-process,
  see companion.bus.broker; or an external one with ``--broker``); the report says which;
* one companion service per drone, each its own process (`swarm-companion run`), as on
  real drones, started below the simulation's priority when there are many of them
  (companion_nice_for: none at 5 drones, 10 nice levels at 50, 13 at 100; see
  lower_priority): a real autopilot and a real broker run on their own hardware, so the
  companions' CPU load must not starve the simulated vehicles, the broker and the
  operator, which share this machine with them;

then sends one `mission start` with a start time, as the operator would (every drone takes
off, waits at its altitude, and the swarm enters coverage together), watches the drones'
status reports (the spread of their coverage-entry times goes into the report),
and writes a report: completion time (steps and seconds), the max-min bound and the exact
optimum on the discovered points, points found against the scene's truth, bytes on the
bus, a trajectory plot like the paper's Fig. 2, and every drone's telemetry log.

Interest points are found by each companion's perception pipeline in the rendered
frames; nothing from the ground truth reaches the drones.

The verdict comes from the vehicles, not from the companions (sitl_harness.vehicles): OK
only when every vehicle, by its own autopilot's state (the mock's simulated truth, or the
telemetry the simulation reads itself from a real autopilot), is disarmed on the ground,
every companion ended on its own, and every interest point was physically entered by
some vehicle's track. The report is always written (also when the simulation fails);
a report that cannot be written is one error line.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

from sitl_harness.errors import HarnessError
from sitl_harness.vehicles import (
    MavlinkRelay,
    VehicleView,
    cells_entered,
    vehicle_problem,
    view_of_state,
)

log = logging.getLogger("sitl_harness.sim")

DEFAULT_CENTRE = (42.6290, 13.2900)  # Amatrice, Italy (2016 earthquake)
#: Modes in which a vehicle nobody commands still gets home by itself (the sim waits for it).
RETURNING_MODES = ("RTL", "SMART_RTL", "LAND", "AUTO")


@dataclass
class SimOptions:
    drones: int = 5
    grid: int = 10
    cell_size: float = 20.0
    seed: int = 0
    policy: str = "auto"  # "auto": the shipped DDQN for the grid if there is one, else bottleneck
    speedup: float = 4.0
    camera_fps: float = 4.0
    broker: str = ""  # host:port of an external broker; "" = embedded
    bus_scheme: str = (
        "delta"  # "delta" (ours) or "naive" (every drone sends its full map every tick)
    )
    autopilots: list[str] = field(default_factory=list)  # external endpoints (no mock)
    out: str = ""
    timeout_s: float = 900.0
    damaged: int = 5
    buildings: int | None = None
    perception: bool = True  # False: hand the scene's damaged cells to the drones as known points
    detector: str = ""  # detector weights for the drones' [perception] ("": the shipped ones)
    dan: str = ""  # DAN weights for the drones' [perception] ("": the shipped ones)
    threshold: float | None = None  # detection threshold (None: the one stored with the detector)
    centre: tuple[float, float] = DEFAULT_CENTRE
    plot: bool = True
    kill_drone_at: float | None = None  # fault: SIGKILL one companion this many seconds into cover
    restart_broker_at: float | None = None  # fault: restart the broker this many seconds into cover
    abort_at: float | None = None  # operator abort this many seconds after start
    cold: bool = (
        False  # mock autopilots boot cold (ArduCopter 4.7's EKF warm-up: armable ~40 s after boot)
    )
    rotation: float = (
        0.0  # grid rotation, degrees clockwise from north (the area is rotated with it)
    )
    armable_timeout_s: float | None = (
        None  # wall s to wait for every vehicle to be armable (None: 300 sim-s)
    )
    settle_s: float = (
        20.0  # simulated s a vehicle left armed outside RTL/LAND is given to start a failsafe
    )
    start_in_s: float | None = None  # wall s from the start to the start time (None: start_lead)
    broker_kind: str = "auto"  # embedded broker: auto (mosquitto if installed), mosquitto, amqtt
    # nice levels the companion processes run below the simulation (vehicles, broker,
    # operator): None = companion_nice_for(drones); 0 = the same priority
    companion_nice: int | None = None
    # called once the bus is up: on_bus(bus_config, mission_text) (`sim --web`: the operator
    # web view attaches to the sim's bus; it must return quickly and not raise)
    on_bus: object | None = field(default=None, repr=False, compare=False)


@dataclass
class SimReport:
    ok: bool
    reason: str
    drones: int
    grid: tuple[int, int]
    policy: str
    truth_cells: list
    found_cells: list
    visited_cells: list
    true_positives: int  # found cells a damaged building's footprint covers
    false_positives: int  # found cells no damaged building covers
    missed: int  # damaged buildings none of whose cells was found
    cover_steps: int | None
    cover_seconds: float | None
    mission_seconds: float
    maxmin_bound: int | None
    tight_bound: int | None
    optimum: int | None
    bus_bytes: int
    bus_messages: int
    bus_by_kind: dict  # topic kind -> (messages, payload bytes)
    bus_bytes_per_s_per_drone: float
    final_states: dict
    waypoint_violations: int
    decision_latency_ms: (
        dict  # per drone: p50, p99 (telemetry showing the target reached -> goto sent)
    )
    cpu_s: dict  # per companion process: CPU seconds (user + system) over the run
    abort_latency_s: (
        dict  # per drone: operator abort sent -> autopilot acknowledged the abort command
    )
    out: str
    entered_cells: list = field(
        default_factory=list
    )  # cells some vehicle's track physically flew over
    vehicles: dict = field(default_factory=dict)  # per drone: its autopilot's state at the end
    companion_exit: dict = field(
        default_factory=dict
    )  # per drone: exit status (None: still running, stopped)
    problems: list = field(default_factory=list)  # why the run is not OK (empty when OK)
    warnings: list = field(default_factory=list)  # outputs that could not be written (tlogs, plot)
    armable_after_s: float | None = (
        None  # simulated s after boot when the last vehicle became armable
    )
    broker: str = ""  # which broker carried the bus
    start_in_s: float | None = None  # the start's lead: start sent -> start time (wall s)
    cover_entry_s: dict = field(
        default_factory=dict
    )  # per drone: first cover:* status, s after the start time (its status stamp)
    cover_entry_spread_s: float | None = None  # last minus first coverage entry
    companion_nice: int | None = None  # nice levels the companions ran below the simulation
    error: str = ""  # the simulation itself failed (one line; traceback in sim-error.txt)
    write_error: str = ""  # report.json could not be written

    def text(self) -> str:
        def f(x, fmt="{}"):
            return "-" if x is None else fmt.format(x)

        ratio = (
            f"{self.cover_steps / self.optimum:.2f}x"
            if self.cover_steps is not None and self.optimum
            else "-"
        )
        lines = [
            f"swarm simulation: {'OK' if self.ok else 'FAILED'} ({self.reason})",
            f"  drones {self.drones}, grid {self.grid[0]} x {self.grid[1]}, policy {self.policy}",
            f"  interest points: damaged buildings {len(self.truth_cells)}, found {len(self.found_cells)} cells "
            f"(true {self.true_positives}, false {self.false_positives}; buildings missed {self.missed}), "
            f"visited {len(self.visited_cells)}",
            f"  coverage phase: {f(self.cover_steps)} steps, {f(self.cover_seconds, '{:.1f}')} s "
            f"(max-min bound {f(self.maxmin_bound)}, tighter bound {f(self.tight_bound)}, "
            f"exact optimum {f(self.optimum)}; ratio to optimum {ratio})",
            f"  mission: {self.mission_seconds:.1f} s wall; broker {self.broker or '-'}",
            f"  start: one command, start time {f(self.start_in_s, '+{:.1f}')} s; coverage "
            f"entered by {len(self.cover_entry_s)} drones, spread {f(self.cover_entry_spread_s, '{:.2f}')} s",
            f"  bus: {self.bus_messages} messages, {self.bus_bytes} bytes "
            f"({self.bus_bytes_per_s_per_drone:.0f} B/s per drone)",
            f"  waypoints outside the area: {self.waypoint_violations}",
            f"  points physically entered: {len(set(map(tuple, self.found_cells)) & set(map(tuple, self.entered_cells)))}"
            f" of {len(self.found_cells)} found",
            "  companions' final states: "
            + ", ".join(f"{d}={s}" for d, s in sorted(self.final_states.items())),
            "  vehicles (their autopilots): "
            + ", ".join(f"{d}={v.get('state', '?')}" for d, v in sorted(self.vehicles.items())),
        ]
        lines += [f"  problem: {p}" for p in self.problems]
        lines += [f"  warning: {w}" for w in self.warnings]
        if self.write_error:
            lines.append(f"  error: {self.write_error}")
        lines.append(f"  output: {self.out} (report.json, trajectories.png, tlogs/, logs/)")
        lines.append(f"  replay on a map: swarm-companion operator --web --replay {self.out}")
        return "\n".join(lines)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def default_policy(rows: int, cols: int) -> str:
    """The shipped DDQN for this grid size if there is one, else bottleneck assignment (the best baseline)."""
    weights = Path(__file__).resolve().parent.parent / "models" / "weights"
    for name in (f"ddqn_{rows}x{cols}.pt", "ddqn_any32.pt" if max(rows, cols) <= 32 else ""):
        if name and (weights / name).exists():
            return "ddqn:" + name.removeprefix("ddqn_").removesuffix(".pt")
    return "bottleneck"


def _autogroup_nice(pid: int | str = "self") -> int | None:
    """The nice value of a process's autogroup, None where the kernel has none."""
    try:
        return int(Path(f"/proc/{pid}/autogroup").read_text().split()[-1])
    except (OSError, ValueError, IndexError):
        return None


#: How many of the simulation's own scheduler shares the companions weigh together, at most.
COMPANION_SHARES = 5.0


def companion_nice_for(drones: int) -> int:
    """Nice levels below the simulation that keep `drones` companions together at about
    COMPANION_SHARES times the simulation's CPU weight (the kernel's weight falls about
    1.25x a nice level): 0 up to 5 drones, 10 at 50, 13 at 100. One process serving every
    vehicle against 50 companions at the same priority got 1/51 of the CPU and its
    vehicles missed their commands (docs/BENCHMARKS.md, "Live swarm")."""
    if drones <= COMPANION_SHARES:
        return 0
    return min(19, round(math.log(drones / COMPANION_SHARES, 1.25)))


def lower_priority(pid: int, increment: int) -> str | None:
    """Run process `pid` (a child just started in a session of its own) `increment` nice
    levels below this process; returns why it could not (one line), or None.

    Both the process's nice and its session's autogroup nice are raised: with Linux's
    autogroup scheduling (the default, /proc/sys/kernel/sched_autogroup_enabled) the CPU
    is shared between sessions first and a nice value counts only inside its session, so
    50 companions in 50 sessions at any nice got 50 shares against the simulation's one
    (bench A/B in docs/BENCHMARKS.md, "Live swarm": nice alone did not help)."""
    if increment <= 0:
        return None
    try:
        os.setpriority(
            os.PRIO_PROCESS, pid, min(19, os.getpriority(os.PRIO_PROCESS, 0) + increment)
        )
        own = _autogroup_nice()
        if own is not None:
            Path(f"/proc/{pid}/autogroup").write_text(str(min(19, own + increment)))
    except OSError as exc:
        return f"cannot lower the priority of process {pid}: {exc.strerror or exc}"
    return None


class Simulation:
    def __init__(self, opts: SimOptions) -> None:
        self.o = opts
        stamp = time.strftime("%Y%m%d-%H%M%S")
        self.out = Path(opts.out or f"runs/sim-{stamp}")
        self.procs: dict[str, subprocess.Popen] = {}
        self.cameras: list = []
        self.swarm = None
        self.broker = None
        self.broker_desc = ""
        self.start_sent = None  # operator.StartSent of the mission start
        self.cover_entry: dict[str, float] = {}  # drone -> stamp (s) of its first cover:* status
        self.relays: list[MavlinkRelay] = []
        self.grid = None
        self.mission = None
        self.tracks: dict[
            str, list[tuple[float, float, float, float]]
        ] = {}  # (wall t, lat, lon, alt_rel)
        self.bus_bytes = 0
        self.bus_messages = 0
        self.bus_by_kind: dict[str, tuple[int, int]] = {}
        self.statuses: dict = {}
        self.cpu: dict[str, float] = {}
        self.abort_sent: float | None = None
        self.ok, self.reason = False, "the simulation did not start"
        self.t_start: float | None = None
        self.t_end: float | None = None
        self.final_views: dict[str, VehicleView] | None = None
        self.report_: SimReport | None = None
        self.warnings: list[str] = []
        self.armable_at: dict[str, float] = {}  # drone -> simulated s after boot when first armable
        self.companion_nice: int | None = None  # set by build()

    # ------------------------------------------------------------------ scenario
    def build(self) -> None:
        from sitl_harness.scene import generate_scene

        o = self.o
        if o.drones < 1 or o.grid < 2 or o.cell_size <= 0:
            raise HarnessError("need >= 1 drone, a grid of >= 2 cells and a positive cell size")
        if o.speedup <= 0 or o.camera_fps <= 0:
            raise HarnessError("speedup and camera fps must be positive")
        if o.companion_nice is not None and not (
            isinstance(o.companion_nice, int) and 0 <= o.companion_nice <= 19
        ):
            raise HarnessError(
                f"companion_nice must be an integer in 0..19, got {o.companion_nice!r}"
            )
        self.companion_nice = (
            companion_nice_for(o.drones) if o.companion_nice is None else o.companion_nice
        )
        if not (math.isfinite(o.rotation) and -360.0 < o.rotation < 360.0):
            raise HarnessError(
                f"rotation must be a finite number of degrees in (-360, 360), got {o.rotation!r}"
            )
        side = o.grid * o.cell_size
        th = math.radians(o.rotation)
        scene_side = side * (
            abs(math.cos(th)) + abs(math.sin(th))
        )  # the rotated area fits in the scene
        n_buildings = (
            o.buildings
            if o.buildings is not None
            else max(o.damaged * 3, int(scene_side**2 / 1600))
        )
        frac = min(1.0, o.damaged / max(n_buildings, 1))
        self.scene = generate_scene(
            o.seed,
            size_m=(scene_side, scene_side),
            centre=o.centre,
            n_buildings=n_buildings,
            damaged_fraction=frac,
        )
        half = side / 2
        inset = half - 0.01  # 1 cm inside, so the area's grid has exactly o.grid cells a side
        self.corners = [
            self.grid_frame_latlon(x, y)
            for x, y in ((-inset, -inset), (inset, -inset), (inset, inset), (-inset, inset))
        ]
        self.home = (*self.grid_frame_latlon(0.0, -half - 10.0), 950.0)
        self.truth = []
        # the drones' grid is the mission's: the same Mission object, through its own validation
        self.grid = self.make_mission([]).grid()
        if (self.grid.rows, self.grid.cols) != (o.grid, o.grid):
            raise RuntimeError(
                f"mission grid is {self.grid.rows} x {self.grid.cols}, expected {o.grid} x {o.grid}"
            )
        # truth: each damaged building's centre cell, and every cell its footprint covers (a
        # point reported in any of those is a true find of that building)
        self.damaged: list[tuple[tuple[int, int], set[tuple[int, int]]]] = []
        for b in self.scene.buildings:
            if b.cls == "damaged":
                lat, lon = self.scene.to_latlon(*b.centre)
                cell = self.grid.to_cell(float(lat), float(lon))
                if cell is not None:
                    self.damaged.append((tuple(cell), self._footprint_cells(b.footprint)))
        self.truth = sorted({c for c, _ in self.damaged})
        self.policy = default_policy(o.grid, o.grid) if o.policy == "auto" else o.policy

    def _footprint_cells(self, footprint) -> set[tuple[int, int]]:
        import numpy as np
        from matplotlib.path import Path as PolyPath

        fp = np.asarray(footprint, dtype=float)
        (e0, n0), (e1, n1) = fp.min(0), fp.max(0)
        ee, nn = np.meshgrid(np.arange(e0, e1 + 0.5, 0.5), np.arange(n0, n1 + 0.5, 0.5))
        pts = np.stack([ee.ravel(), nn.ravel()], 1)
        pts = pts[PolyPath(fp).contains_points(pts)]
        lat, lon = self.scene.to_latlon(pts[:, 0], pts[:, 1])
        rows, cols, inside = self.grid.to_cells(np.asarray(lat), np.asarray(lon))
        return {(int(r), int(c)) for r, c, ok in zip(rows, cols, inside, strict=True) if ok}

    def grid_frame_latlon(self, x: float, y: float) -> tuple[float, float]:
        """(lat, lon) of a point `x` metres along the grid's east (cols) axis and `y` along its
        north (rows) axis from the scene centre: the grid frame, rotated by ``rotation``
        clockwise from north as geo.grid defines it."""
        th = math.radians(self.o.rotation)
        lat, lon = self.scene.to_latlon(
            x * math.cos(th) + y * math.sin(th), -x * math.sin(th) + y * math.cos(th)
        )
        return float(lat), float(lon)

    def make_mission(self, videos: list[str]):
        """The mission as a geo Mission object, validated as every drone will read it
        (``loads_mission(mission.to_toml())``: the text sent is the text checked)."""
        from geo import Camera
        from geo.area import MissionArea
        from geo.mission import (
            Altitudes,
            DroneSpec,
            Home,
            KnownPoint,
            Mission,
            Speeds,
            loads_mission,
        )

        o = self.o
        alt = Altitudes(transit=40.0, cover=30.0, layer_spacing=3.0)
        mock = not o.autopilots
        drones = tuple(
            DroneSpec(
                f"d{i + 1}",
                alt.cover + i * alt.layer_spacing,
                alt.transit + i * alt.layer_spacing,
                sysid=i + 1 if mock else None,
                video=(videos[i] or None) if videos else None,
            )
            for i in range(o.drones)
        )
        points: tuple = ()
        if not o.perception and self.grid is not None:
            points = tuple(
                KnownPoint(*self.grid.cell_center(r, c), label="truth") for r, c in self.truth
            )
        camera = {"width": 640, "height": 480, "hfov_deg": 90.0}
        mission = Mission(
            id=f"sim-{o.seed}",
            description="swarm-companion simulation",
            area=MissionArea([self.corners]),
            cell_size=float(o.cell_size),
            rotation_deg=float(o.rotation),
            altitudes=alt,
            speeds=Speeds(transit=8.0, cover=5.0),
            acceptance_radius=round(min(3.0, o.cell_size / 4), 1),
            drones=drones,
            interest_points=points,
            home=Home(*self.home),
            camera=Camera.from_fov(640, 480, 90.0),
            _camera_table=camera,
        )
        return loads_mission(mission.to_toml(), source="sim mission")

    def launch_points(self) -> list[tuple[float, float, float]]:
        """The mock vehicles' homes: spread along the area's southern edge (in the grid
        frame), 10 m outside it."""
        o, side = self.o, self.o.grid * self.o.cell_size
        return [
            (
                *self.grid_frame_latlon(
                    (i + 0.5 - o.drones / 2) * side / o.drones, -side / 2 - 10.0
                ),
                self.home[2],
            )
            for i in range(o.drones)
        ]

    def start_autopilots(self) -> list[str]:
        """Endpoints for the companions: the mock's, or the relays' in front of real autopilots."""
        if self.o.autopilots:
            return [r.endpoint for r in self.relays]
        from sitl_harness.mock_autopilot import MockSwarm

        self.swarm = MockSwarm(
            self.o.drones,
            self.home,
            speedup=self.o.speedup,
            homes=self.launch_points(),
            tlog_dir=str(self.out / "tlogs"),
            seed=self.o.seed,
            warmup=bool(self.o.cold),
            params={"WPNAV_SPEED": 500.0, "RTL_ALT": 1500.0},
        )
        self.swarm.start()
        return [self.swarm.endpoint(i, "udp") for i in range(self.o.drones)]

    async def start_relays(self) -> None:
        """Real autopilots: a relay in front of each (the sim reads and records their
        telemetry itself), then the area placed where they are (its southern edge 10 m
        north of the vehicles' mean position), since their homes are theirs, not ours."""
        if len(self.o.autopilots) != self.o.drones:
            raise HarnessError(
                f"{len(self.o.autopilots)} autopilot endpoints for {self.o.drones} drones"
            )
        (self.out / "tlogs").mkdir(parents=True, exist_ok=True)
        for i, url in enumerate(self.o.autopilots):
            relay = MavlinkRelay(url, str(self.out / "tlogs" / f"d{i + 1}.tlog"), name=f"d{i + 1}")
            try:
                await asyncio.to_thread(relay.start)
            except (OSError, ValueError) as exc:
                raise HarnessError(f"--autopilot {url}: cannot open: {exc}") from None
            self.relays.append(relay)
        t0 = time.time()
        while not all(r.view().has_position for r in self.relays):
            if time.time() - t0 > 60.0:
                missing = [r.name for r in self.relays if not r.view().has_position]
                raise TimeoutError(
                    f"no position from the autopilot of {', '.join(missing)} in 60 s"
                )
            for r in self.relays:
                if not r.view().has_position:
                    r.request_streams()
            await asyncio.sleep(1.0)
        views = [r.view() for r in self.relays]
        lat = sum(v.lat for v in views) / len(views)
        lon = sum(v.lon for v in views) / len(views)
        from geo.projection import LocalProjection

        proj = LocalProjection(
            lat, lon
        )  # the area centre: half the area + 10 m north of the vehicles
        th, d = math.radians(self.o.rotation), self.o.grid * self.o.cell_size / 2 + 10.0
        clat, clon = proj.inverse(d * math.sin(th), d * math.cos(th))
        self.o = dataclasses.replace(self.o, centre=(float(clat), float(clon)))
        log.info("real autopilots located", extra={"centre": self.o.centre, "drones": len(views)})

    def view(self, i: int) -> VehicleView:
        """Vehicle `i` as its autopilot is (mock: simulated truth) or reports itself (telemetry
        the relay read), never as its companion says."""
        if self.swarm is not None:
            v = self.swarm.vehicles[i]
            ok = v.position_ok() if hasattr(v, "position_ok") else None  # GUIDED's pre-arm needs it
            return view_of_state(self.swarm.state(i), ok)
        if i < len(self.relays):
            return self.relays[i].view()
        return VehicleView(source="none")

    def views(self) -> dict[str, VehicleView]:
        return {f"d{i + 1}": self.view(i) for i in range(self.o.drones)}

    def start_cameras(self) -> list[str]:
        """One MJPEG camera per drone, rendered from its vehicle's pose: the mock's truth, or
        (real autopilots) the telemetry the relay reads, so perception works with both."""
        if not self.o.perception:
            return []
        from geo import Camera, Pose
        from sitl_harness.camera import SimCamera
        from sitl_harness.mjpeg import MjpegServer

        cam = Camera.from_fov(640, 480, 90.0)
        urls = []
        for i in range(self.o.drones):
            sim = SimCamera(self.scene, cam, seed=self.o.seed * 100 + i, drop_prob=0.01)

            def pose_at(i=i):
                st = self.view(i)
                if not st.has_position:
                    return None
                height = max(
                    st.alt_rel, 1.0
                )  # on the ground the camera sees the ground 1 m below it
                return (
                    Pose(st.lat, st.lon, height, st.roll, st.pitch, st.yaw),
                    (st.vn, st.ve, st.vd),
                    0.0,
                )

            def frame(sim=sim, pose_at=pose_at):
                # rendered when the client asks: the frame shows the vehicle's pose at send
                # time, as a real camera's would (a render thread added up to a period of lag,
                # which at speed-up 4 put interest points a cell behind)
                at = pose_at()
                if at is None:
                    return None  # no position yet (real autopilot): no frame
                pose, velocity, yaw_rate = at
                return sim.render(pose, velocity=velocity, yaw_rate=yaw_rate).image

            server = MjpegServer(frame, port=0, fps=self.o.camera_fps).start()
            self.cameras.append(server)
            urls.append(server.url)
        return urls

    async def start_broker(self) -> tuple[str, int]:
        if self.o.broker:
            host, _, port = self.o.broker.rpartition(":")
            self.broker_desc = f"external {self.o.broker}"
            log.info("broker", extra={"broker": self.broker_desc})
            return host or "127.0.0.1", int(port)
        from companion.bus import EmbeddedBroker

        self.broker = await EmbeddedBroker("127.0.0.1", 0, kind=self.o.broker_kind).start()
        self.broker_desc = self.broker.describe()
        log.info("broker", extra={"broker": self.broker_desc})
        return "127.0.0.1", self.broker.port

    def drone_config(self, i: int, endpoint: str, host: str, port: int):
        """Drone `i`'s service configuration, as a ServiceConfig object."""
        from companion.autopilot import LinkConfig
        from companion.bus.config import BusConfig
        from companion.config import (
            DroneSection,
            PerceptionSection,
            PlannerSection,
            SafetySection,
            ServiceConfig,
        )

        bus = {
            "host": host,
            "port": port,
            "mission": f"sim-{self.o.seed}",
            "scheme": self.o.bus_scheme,
            "state_dir": str(
                (self.out / "state" / f"d{i + 1}").resolve()
            ),  # this run's, not the user's
        }
        safety: dict = {"peer_stale_s": 10.0}
        if self.swarm is not None:
            # the companion's heartbeats are 1 s apart in wall time, `speedup` s in the mock's
            # time: its GCS failsafe needs a grace of a few of them (ArduPilot allows 120 s)
            default = SafetySection().gcs_failsafe_timeout_s
            safety["gcs_failsafe_timeout_s"] = float(min(120.0, max(default, 4.0 * self.o.speedup)))
        return ServiceConfig(
            drone=DroneSection(id=f"d{i + 1}", mission="mission.toml"),
            autopilot=LinkConfig(url=endpoint, connect_timeout=30.0),
            bus=BusConfig(**bus),
            planner=PlannerSection(
                policy=self.policy, tick_s=round(max(0.05, 0.5 / self.o.speedup), 3)
            ),
            safety=SafetySection(**safety),
            perception=PerceptionSection(
                detector=str(Path(self.o.detector).resolve()) if self.o.detector else None,
                dan=str(Path(self.o.dan).resolve()) if self.o.dan else None,
                threshold=self.o.threshold,
            ),
        )

    def write_configs(self, endpoints: list[str], host: str, port: int) -> list[Path]:
        from companion.config import dumps_config

        paths = []
        for i in range(self.o.drones):
            p = self.out / f"d{i + 1}.toml"
            _write_text(p, dumps_config(self.drone_config(i, endpoints[i], host, port)))
            paths.append(p)
        return paths

    def spawn(self, drone: str, config: Path) -> None:
        logf = open(self.out / "logs" / f"{drone}.jsonl", "wb")  # noqa: SIM115 - owned by the process
        env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        self.procs[drone] = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "swarm_companion.cli",
                "--log-format",
                "json",
                "run",
                "--config",
                str(config),
                "--exit-when-done",
            ],
            stdout=logf,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
        # set at once, from here (a preexec_fn is not safe in this threaded process): the
        # child is still importing, and the threads it starts later inherit its nice
        problem = lower_priority(self.procs[drone].pid, self.companion_nice or 0)
        if problem is not None:
            log.warning(
                "companion at the simulation's priority", extra={"drone": drone, "error": problem}
            )

    # ------------------------------------------------------------------ running
    async def run(self) -> SimReport:
        """Fly the mission and return the report. The report is always written to
        ``report.json`` (and returned), also when the simulation fails: a failure is the
        report's ``error``; only bad settings (HarnessError) and interruptions propagate,
        after the report is written."""
        try:
            (self.out / "logs").mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise HarnessError(
                f"--out {self.out}: cannot create the output folder: {exc.strerror or exc}"
            ) from None
        self.t_wall0 = time.time()
        error = ""
        try:
            await self._fly()
        except Exception as exc:  # noqa: BLE001 - the report says what happened, then we go on
            error = f"{type(exc).__name__}: {exc}"
            self.ok, self.reason = False, f"simulation error: {error}"
            log.error("simulation failed", extra={"error": error})
            with contextlib.suppress(OSError):
                _write_text(self.out / "sim-error.txt", traceback.format_exc())
            if isinstance(exc, HarnessError):
                raise
        finally:
            try:
                if self.final_views is None:
                    self.final_views = self._snapshot_views()
                self.t_end = self.t_end or time.time()
                try:
                    await self.stop()
                except Exception as exc:  # noqa: BLE001 - stopping must not lose the report
                    log.error(
                        "stopping the simulation failed",
                        extra={"error": f"{type(exc).__name__}: {exc}"},
                    )
            finally:
                self.report_ = self._safe_report(error)
                self.write_report(self.report_)
        return self.report_

    async def _fly(self) -> None:
        from companion.bus import BusConfig, OperatorClient

        if self.o.autopilots:
            await self.start_relays()
        self.build()
        endpoints = self.start_autopilots()
        videos = self.start_cameras()
        self.mission = self.make_mission(videos)
        mission_text = self.mission.to_toml()
        _write_text(self.out / "mission.toml", mission_text)
        host, port = await self.start_broker()
        configs = self.write_configs(endpoints, host, port)
        for i, cfg in enumerate(configs):
            self.spawn(f"d{i + 1}", cfg)
        # keepalive 30 s: the simulation's own loop (operator, tap, tracks) is starved on a
        # loaded machine, and a broker that misses its pings drops the operator
        bus = BusConfig(host=host, port=port, mission=f"sim-{self.o.seed}", keepalive_s=30)
        if callable(self.o.on_bus):
            self.o.on_bus(bus, mission_text)
        op = OperatorClient(bus)
        await op.__aenter__()
        tasks = [
            asyncio.create_task(self._tap(host, port, bus.prefix)),
            asyncio.create_task(self._track()),
        ]
        try:
            # the operator's session; closed below, where a failed close is a warning, not a lost run
            tasks.append(asyncio.create_task(self._collect(op)))
            await self._wait(
                lambda: len(self.statuses) >= self.o.drones,
                self.ready_timeout(),
                "companions ready",
            )
            await self._wait_armable()
            lead = self.start_lead()
            self.start_sent = await op.start(mission_text, start_in=lead)
            self.t_start = time.time()
            log.info("mission started", extra={"drones": self.o.drones, "start_in_s": lead})
            tasks.append(asyncio.create_task(self._faults(op, self.t_start)))
            tasks.append(
                asyncio.create_task(
                    self._resend_start(op, mission_text, self.start_sent.start_at_us)
                )
            )
            deadline = self.t_start + self.o.timeout_s
            self.reason = f"timeout ({self.o.timeout_s:.0f} s)"
            while time.time() < deadline:
                await asyncio.sleep(0.5)
                alive = [d for d, p in self.procs.items() if p.poll() is None]
                states = {d: self.statuses[d].status.state for d in self.statuses}
                if (
                    not alive
                ):  # with --exit-when-done a companion exits 0 once landed, 1 on a failure
                    failed = sorted(d for d, p in self.procs.items() if p.returncode != 0)
                    self.ok = (
                        not failed
                    )  # their last status may not have reached us; the vehicles decide the rest
                    self.reason = (
                        "every companion finished (exit status 0)"
                        if self.ok
                        else f"every companion exited ({', '.join(failed)} with a failure)"
                    )
                    break
                if all(states.get(d) in ("landed", "failed") for d in alive):
                    self.ok = all(states.get(d) == "landed" for d in alive)
                    self.reason = "every drone landed" if self.ok else "a drone failed"
                    break
            await asyncio.sleep(0.5)  # the last status reports still on their way
            self.t_end = time.time()
            await self._settle(deadline)
            self.final_views = self._snapshot_views()
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            try:
                await op.__aexit__(None, None, None)
            except Exception as exc:  # noqa: BLE001
                self.warnings.append(
                    f"the operator client did not close cleanly: {type(exc).__name__}: {exc}"
                )
                log.error("operator client close failed", extra={"error": str(exc)})

    def _snapshot_views(self) -> dict[str, VehicleView]:
        try:
            return self.views()
        except Exception as exc:  # noqa: BLE001 - a stopped swarm: no views
            log.error("cannot read the vehicles' state", extra={"error": str(exc)})
            return {}

    async def _wait_armable(self) -> None:
        """Wait until every autopilot says it can arm (pre-arm checks pass; a real autopilot
        that does not report them: until it has a position), instead of assuming it: a cold
        ArduCopter refuses to arm for ~40 s after boot."""
        timeout = self.o.armable_timeout_s or max(60.0, 300.0 / self.o.speedup)
        t0 = time.time()
        logged = False
        while True:
            views = self.views()
            waiting = [
                d
                for d, v in views.items()
                if v.armable is False
                or v.position_ok is False
                or (v.armable is None and not v.has_position)
            ]
            if not waiting:
                if logged:
                    log.info(
                        "every autopilot armable", extra={"waited_s": round(time.time() - t0, 1)}
                    )
                return
            if not logged:
                log.info("waiting for the autopilots to be armable", extra={"drones": waiting})
                logged = True
            if time.time() - t0 > timeout:
                raise TimeoutError(
                    f"autopilot of {', '.join(waiting)} not armable after {timeout:.0f} s"
                )
            dead = [d for d, p in self.procs.items() if p.poll() is not None]
            if dead:
                raise RuntimeError(
                    f"companion {dead[0]} exited early (see {self.out}/logs/{dead[0]}.jsonl)"
                )
            await asyncio.sleep(0.2)

    async def _settle(self, deadline: float) -> None:
        """The companions are done; a vehicle whose companion died may still be flying. One
        that is returning or landing by itself (its autopilot's failsafe) is waited for;
        one left in another mode gets ``settle_s`` (simulated) for a failsafe to begin."""
        hold_since: dict[str, float] = {}
        while time.time() < deadline:
            flying = {d: v for d, v in self.views().items() if v.armed or not v.on_ground}
            if not flying:
                return
            now = time.time()
            for d, v in flying.items():
                if v.mode in RETURNING_MODES:
                    hold_since.pop(d, None)
                else:
                    hold_since.setdefault(d, now)
            if all(
                d in hold_since and now - hold_since[d] > self.o.settle_s / self.o.speedup
                for d in flying
            ):
                return
            await asyncio.sleep(0.5)

    async def _wait(self, cond, timeout: float, what: str) -> None:
        t0 = time.time()
        while not cond():
            if time.time() - t0 > timeout:
                raise TimeoutError(f"timed out waiting for {what}")
            dead = [d for d, p in self.procs.items() if p.poll() is not None]
            if dead:
                raise RuntimeError(
                    f"companion {dead[0]} exited early (see {self.out}/logs/{dead[0]}.jsonl)"
                )
            await asyncio.sleep(0.2)

    def ready_timeout(self) -> float:
        """Wall s to wait for every companion's first status: 120 s, or 12 s a companion
        over this machine's cores where that is more. Each needs ~4 CPU-s to start (its
        imports and policy) and they start together, so the first reports only when most
        have: 50 drones on 2 shared cores had 3 of 50 on the bus after 125 s."""
        return max(120.0, 12.0 * self.o.drones / (os.cpu_count() or 1))

    def start_lead(self) -> float:
        """Wall seconds from the start to the start time: ``start_in_s``, or enough for
        preflight (~20 simulated s) and the climb of the highest layer at 2 m/s, plus 2 s
        and 0.1 s a drone for the companions' work on a loaded machine."""
        if self.o.start_in_s is not None:
            return self.o.start_in_s
        top = max(d.cover_alt for d in self.mission.drones)
        return round((20.0 + top / 2.0) / self.o.speedup + 2.0 + 0.1 * self.o.drones, 1)

    async def _resend_start(self, op, mission_text: str, start_at_us: int) -> None:
        """Commands are not retained: a drone whose subscription came up just after the start
        missed it. Re-send it to each drone still reporting idle (to that drone only), with
        the same start time (a late drone enters coverage at once, planning with the
        others' state as it is)."""
        for _ in range(10):
            await asyncio.sleep(2.0)
            for drone, rep in list(self.statuses.items()):
                if rep.status.state == "idle":
                    log.info("start re-sent", extra={"drone": drone})
                    await op.start(mission_text, drones=drone, start_at_us=start_at_us)

    async def _collect(self, op) -> None:
        async for rep in op.status():
            self.statuses[rep.drone] = rep
            if rep.status.state.startswith("cover") and self.start_sent is not None:
                self.cover_entry.setdefault(rep.drone, rep.stamp)

    async def _tap(self, host: str, port: int, prefix: str) -> None:
        """Count every payload on the mission's topics (what the bus carried)."""
        import aiomqtt

        while True:
            try:
                async with aiomqtt.Client(
                    host, port, identifier=f"sim-tap-{os.getpid()}"
                ) as client:
                    await client.subscribe(f"{prefix}/#", qos=0)
                    async for msg in client.messages:
                        size = (
                            len(msg.payload) if isinstance(msg.payload, (bytes, bytearray)) else 0
                        )
                        self.bus_messages += 1
                        self.bus_bytes += size
                        kind = self._topic_kind(str(msg.topic), prefix)
                        n, b = self.bus_by_kind.get(kind, (0, 0))
                        self.bus_by_kind[kind] = (n + 1, b + size)
            except aiomqtt.MqttError:
                await asyncio.sleep(0.5)

    @staticmethod
    def _topic_kind(topic: str, prefix: str) -> str:
        """swarm/<mission>/<a>/<drone>/<kind> -> "<a>/<kind>" (the drone id folded away)."""
        parts = topic.removeprefix(prefix + "/").split("/")
        return "/".join(parts[:1] + parts[2:]) if len(parts) > 2 else "/".join(parts)

    async def _track(self) -> None:
        """Every vehicle's track, from its autopilot (mock truth or the relay's telemetry)."""
        k = 0
        while True:
            if k % 5 == 0:
                self.cpu.update(self._cpu_seconds())  # sampled: companions exit once landed
            k += 1
            now = time.time()
            for i, (d, v) in enumerate(self.views().items()):
                if v.has_position:
                    self.tracks.setdefault(d, []).append((now, v.lat, v.lon, v.alt_rel))
                if (
                    v.armable
                    and v.position_ok is not False
                    and d not in self.armable_at
                    and self.swarm is not None
                ):
                    self.armable_at[d] = round(
                        getattr(self.swarm.state(i), "time_boot_s", math.nan), 1
                    )
            await asyncio.sleep(0.1)

    async def _faults(self, op, t_start: float) -> None:
        events = sorted(
            (t, k)
            for k, t in (
                ("kill", self.o.kill_drone_at),
                ("broker", self.o.restart_broker_at),
                ("abort", self.o.abort_at),
            )
            if t is not None
        )
        for at, kind in events:
            await asyncio.sleep(max(0.0, t_start + at - time.time()))
            if kind == "kill":
                victim = f"d{self.o.drones}"
                log.warning("fault: killing a companion", extra={"drone": victim})
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.procs[victim].pid, signal.SIGKILL)
                self.statuses.pop(victim, None)
            elif kind == "broker" and self.broker is not None:
                log.warning("fault: restarting the broker")
                await self.broker.stop()
                await asyncio.sleep(1.0)
                await self.broker.start()  # the same kind, on the same port
            elif kind == "abort":
                log.warning("operator abort")
                self.abort_sent = time.time()
                await op.abort("rtl")

    def _cpu_seconds(self) -> dict[str, float]:
        ticks = os.sysconf("SC_CLK_TCK")
        out = {}
        for d, p in self.procs.items():
            with contextlib.suppress(OSError, IndexError, ValueError):
                fields = Path(f"/proc/{p.pid}/stat").read_text().rsplit(")", 1)[1].split()
                out[d] = (int(fields[11]) + int(fields[12])) / ticks
        return out

    async def stop(self) -> None:
        self.cpu.update(self._cpu_seconds())
        for p in self.procs.values():
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
        t0 = time.time()
        while any(p.poll() is None for p in self.procs.values()) and time.time() - t0 < 15:
            await asyncio.sleep(0.2)
        for p in self.procs.values():
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for cam in self.cameras:
            cam.stop()
        if self.swarm is not None:
            self.swarm.stop()
        for relay in self.relays:
            relay.stop()
        if self.broker is not None:
            await self.broker.close()

    # ------------------------------------------------------------------ report
    def _events(self) -> list[dict]:
        events = []
        for path in sorted((self.out / "logs").glob("*.jsonl")):
            for line in path.read_text(errors="replace").splitlines():
                if line.startswith("{"):
                    with contextlib.suppress(json.JSONDecodeError):
                        events.append(json.loads(line))
        return events

    def _safe_report(self, error: str = "") -> SimReport:
        """The report, whatever state the run ended in (a report that fails to build is a
        minimal one saying why)."""
        mission_seconds = (self.t_end or time.time()) - self.t_start if self.t_start else 0.0
        try:
            rep = self.report(self.ok, self.reason, mission_seconds, time.time() - self.t_wall0)
        except Exception as exc:  # noqa: BLE001
            log.error("report incomplete", extra={"error": f"{type(exc).__name__}: {exc}"})
            g = (
                (self.grid.rows, self.grid.cols)
                if self.grid is not None
                else (self.o.grid, self.o.grid)
            )
            rep = SimReport(
                ok=False,
                reason=self.reason,
                drones=self.o.drones,
                grid=g,
                policy=getattr(self, "policy", self.o.policy),
                truth_cells=[],
                found_cells=[],
                visited_cells=[],
                true_positives=0,
                false_positives=0,
                missed=0,
                cover_steps=None,
                cover_seconds=None,
                mission_seconds=mission_seconds,
                maxmin_bound=None,
                tight_bound=None,
                optimum=None,
                bus_bytes=self.bus_bytes,
                bus_messages=self.bus_messages,
                bus_by_kind={},
                bus_bytes_per_s_per_drone=0.0,
                final_states={},
                waypoint_violations=0,
                decision_latency_ms={},
                cpu_s=dict(self.cpu),
                abort_latency_s={},
                out=str(self.out),
                vehicles={d: v.to_dict() for d, v in (self.final_views or {}).items()},
                problems=[self.reason, f"report incomplete: {type(exc).__name__}: {exc}"],
            )
        if error:
            rep.error = error
            rep.ok = False
            if rep.reason != self.reason:
                rep.problems.insert(0, self.reason)
                rep.reason = self.reason
        return rep

    def write_report(self, report: SimReport) -> None:
        """report.json first (it matters most), then the plot; a write that fails is one
        line in the log and in the report (``write_error`` / ``warnings``)."""
        try:
            _write_text(
                self.out / "report.json", json.dumps(asdict(report), indent=2, default=list)
            )
        except OSError as exc:
            report.write_error = f"cannot write {self.out / 'report.json'}: {exc.strerror or exc}"
            log.error("report not written", extra={"error": report.write_error})
        if self.o.plot and self.grid is not None:
            try:
                self.plot(report)
            except Exception as exc:  # noqa: BLE001 - a plot is not worth a lost run
                report.warnings.append(f"trajectories.png not written: {type(exc).__name__}: {exc}")
                log.error("plot not written", extra={"error": str(exc)})

    def _problems(
        self, ok: bool, reason: str, found: list, visited: list, entered: set, missed: int
    ) -> list[str]:
        """Why the run is not OK: the companions' end, each vehicle's own state, each
        companion's exit, and the points no vehicle physically entered."""
        problems = [] if ok else [reason]
        for d, p in sorted(self.procs.items()):
            rc = p.returncode if p.poll() is not None else None
            if rc is not None and rc != 0 and not (rc == -signal.SIGTERM and self.t_end):
                how = f"killed by signal {-rc}" if rc < 0 else f"exit status {rc}"
                problems.append(f"companion {d} died ({how})")
        for d, v in sorted((self.final_views or {}).items()):
            problem = vehicle_problem(v)
            if problem is not None:
                problems.append(f"vehicle {d} not disarmed on the ground: {problem}")
        if self.final_views is not None and len(self.final_views) < self.o.drones:
            problems.append("the vehicles' final state could not be read")
        if missed:
            problems.append(f"{missed} damaged building(s) never found")
        never = sorted(set(found) - entered)
        if never:
            problems.append(f"points no vehicle entered: {never}")
        claimed = sorted(set(visited) - entered)
        if claimed:
            problems.append(f"claimed visited but no vehicle entered: {claimed}")
        return problems

    def report(self, ok: bool, reason: str, mission_seconds: float, wall: float) -> SimReport:
        from world.bounds import maxmin_bound
        from world.core import Instance
        from world.optimum import optimal_plan

        ev = self._events()
        found = sorted(
            {tuple(e["cell"]) for e in ev if e.get("msg") == "point found"}
            | ({tuple(c) for c in self.truth} if not self.o.perception else set())
        )
        visited = sorted({tuple(e["cell"]) for e in ev if e.get("msg") == "point visited"})
        starts = {e["drone"]: e for e in ev if e.get("msg") == "coverage phase"}
        completes = [e for e in ev if e.get("msg") == "coverage complete"]
        violations = sum(1 for e in ev if e.get("msg") == "unsafe target refused")
        truth = {tuple(c) for c in self.truth}
        covered = set().union(*(cells for _, cells in self.damaged)) | truth
        tp = len(set(found) & covered)
        missed = sum(1 for c, cells in self.damaged if not (cells | {c}) & set(found))
        cover_steps = max((e["moves"] for e in completes), default=None)
        cover_seconds = None
        if starts and completes:
            cover_seconds = max(e["ts"] for e in completes) - min(e["ts"] for e in starts.values())
        bound = tight = opt = None
        cells = [tuple(e["cell"]) for e in starts.values() if e.get("cell")]
        if cells and found:
            inst = Instance(self.grid.rows, self.grid.cols, tuple(cells), tuple(found))
            bound = int(maxmin_bound(inst))
            with contextlib.suppress(Exception):
                from world.bounds import subset_bound

                tight = int(subset_bound(inst, 3))
            with contextlib.suppress(ValueError):
                opt = int(optimal_plan(inst).time)
        final = {d: r.status.state for d, r in self.statuses.items()}
        abort = {}
        if self.abort_sent is not None:
            abort = {
                e["drone"]: round(e["ts"] - self.abort_sent, 4)
                for e in ev
                if e.get("msg") == "abort commanded" and e.get("reason") == "operator abort"
            }
        latency: dict[str, dict[str, float]] = {}
        for e in ev:
            if e.get("msg") == "waypoint" and "latency_ms" in e:
                latency.setdefault(e["drone"], []).append(e["latency_ms"])
        import numpy as np

        latency = {
            d: {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "n": len(v)}
            for d, v in sorted(latency.items())
        }
        entered = set()
        for track in self.tracks.values():
            entered |= cells_entered(self.grid, track)
        problems = self._problems(ok, reason, found, visited, entered, missed)
        warnings = list(self.warnings)
        tlog_errors = (
            sum(getattr(self.swarm.counters(i), "tlog_errors", 0) for i in range(self.o.drones))
            if self.swarm is not None
            else 0
        )
        tlog_errors += sum(r.tlog_errors for r in self.relays)
        if tlog_errors:
            warnings.append(f"{tlog_errors} tlog(s) could not be written (full disk?): see the log")
        rtt = f"every vehicle disarmed on the ground, every point entered ({reason})"
        return SimReport(
            ok=not problems,
            reason=problems[0] if problems else rtt,
            drones=self.o.drones,
            grid=(self.grid.rows, self.grid.cols),
            policy=self.policy,
            truth_cells=sorted(truth),
            found_cells=found,
            visited_cells=visited,
            true_positives=tp,
            false_positives=len(set(found) - covered),
            missed=missed,
            cover_steps=cover_steps,
            cover_seconds=cover_seconds,
            mission_seconds=mission_seconds,
            maxmin_bound=bound,
            tight_bound=tight,
            optimum=opt,
            bus_bytes=self.bus_bytes,
            bus_messages=self.bus_messages,
            bus_by_kind=dict(sorted(self.bus_by_kind.items())),
            bus_bytes_per_s_per_drone=self.bus_bytes / max(wall, 1e-9) / self.o.drones,
            final_states=final,
            waypoint_violations=violations,
            decision_latency_ms=latency,
            cpu_s=dict(self.cpu),
            abort_latency_s=abort,
            out=str(self.out),
            entered_cells=sorted(entered),
            vehicles={d: v.to_dict() for d, v in sorted((self.final_views or {}).items())},
            companion_exit={d: p.returncode for d, p in sorted(self.procs.items())},
            problems=problems,
            warnings=warnings,
            armable_after_s=max(self.armable_at.values())
            if len(self.armable_at) == self.o.drones
            else None,
            companion_nice=self.companion_nice,
            **self._start_figures(),
        )

    def _start_figures(self) -> dict:
        """The start's lead, and when each drone entered coverage (its first cover:* status,
        s after the start time), for the report."""
        from companion.bus.clock import to_s

        sent = self.start_sent
        if sent is None:
            return {"broker": self.broker_desc}
        at = to_s(sent.start_at_us or sent.stamp_us)
        entry = {d: round(t - at, 3) for d, t in sorted(self.cover_entry.items())}
        return {
            "broker": self.broker_desc,
            "start_in_s": round(to_s(sent.start_at_us - sent.stamp_us), 3)
            if sent.start_at_us
            else 0.0,
            "cover_entry_s": entry,
            "cover_entry_spread_s": round(max(entry.values()) - min(entry.values()), 3)
            if entry
            else None,
        }

    def plot(self, report: SimReport) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 7))
        g = self.grid
        for k in range(g.rows + 1):
            ax.axhline(k, color="0.85", lw=0.6)
        for k in range(g.cols + 1):
            ax.axvline(k, color="0.85", lw=0.6)
        for d, pts in sorted(self.tracks.items()):
            if not pts:
                continue
            x, y = g.to_grid_xy([p[1] for p in pts], [p[2] for p in pts])  # any rotation
            xs, ys = list(x / g.cell_size), list(y / g.cell_size)
            ax.plot(xs, ys, lw=1.2, label=d)
            ax.plot(xs[-1], ys[-1], "o", ms=6)
        visited = set(map(tuple, report.visited_cells))
        for r, c in report.found_cells:
            ax.plot(c + 0.5, r + 0.5, "^", ms=11, color="green" if (r, c) in visited else "red")
        for r, c in report.truth_cells:
            ax.plot(c + 0.5, r + 0.5, "s", ms=15, mfc="none", mec="black")
        ax.set_xlim(-1, g.cols + 1)
        ax.set_ylim(-1.5, g.rows + 1)
        ax.set_aspect("equal")
        ax.set_xlabel("col (cells east)")
        ax.set_ylabel("row (cells north)")
        ax.set_title(
            f"{report.drones} drones, {g.rows}x{g.cols}: found (triangles; green = visited), "
            "truth (squares)",
            fontsize=9,
        )
        ax.legend(fontsize=7, loc="upper right")
        fig.savefig(self.out / "trajectories.png", dpi=110, bbox_inches="tight")
        plt.close(fig)


def _write_text(path: Path, text: str) -> None:
    """Every file the simulation writes goes through here (tests inject failures)."""
    path.write_text(text)


def run_simulation(opts: SimOptions) -> SimReport:
    return asyncio.run(Simulation(opts).run())
