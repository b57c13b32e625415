"""The SITL-style swarm simulation (`swarm-companion sim`): the whole swarm on one machine.

It starts, on loopback:

* N mock ArduCopter autopilots (sitl_harness.autopilot, real MAVLink 2 over UDP), each
  writing a .tlog;
* one simulated downward camera per drone, rendered from the vehicle's true pose over a
  synthetic disaster scene and served as MJPEG over HTTP (the companion reads it with
  OpenCV VideoCapture, as it would a real camera);
* an MQTT broker (embedded amqtt, or an external one with ``--broker``);
* one companion service per drone, each its own process (`swarm-companion run`), as on
  real drones;

then sends `mission start` as the operator would, watches the drones' status reports,
and writes a report: completion time (steps and seconds), the max-min bound and the exact
optimum on the discovered points, points found against the scene's truth, bytes on the
bus, a trajectory plot like the paper's Fig. 2, and every drone's telemetry log.

Interest points are found by each companion's perception pipeline in the rendered
frames; nothing from the ground truth reaches the drones.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from sitl_harness.errors import HarnessError

log = logging.getLogger("sitl_harness.sim")

DEFAULT_CENTRE = (42.6290, 13.2900)  # Amatrice, Italy (2016 earthquake)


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
    bus_scheme: str = "delta"  # "delta" (ours) or "naive" (every drone sends its full map every tick)
    autopilots: list[str] = field(default_factory=list)  # external endpoints (no mock)
    out: str = ""
    timeout_s: float = 900.0
    damaged: int = 5
    buildings: int | None = None
    perception: bool = True  # False: hand the scene's damaged cells to the drones as known points
    centre: tuple[float, float] = DEFAULT_CENTRE
    plot: bool = True
    kill_drone_at: float | None = None  # fault: SIGKILL one companion this many seconds into cover
    restart_broker_at: float | None = None  # fault: restart the broker this many seconds into cover
    abort_at: float | None = None  # operator abort this many seconds after start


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
    decision_latency_ms: dict  # per drone: p50, p99 (telemetry showing the target reached -> goto sent)
    cpu_s: dict  # per companion process: CPU seconds (user + system) over the run
    abort_latency_s: dict  # per drone: operator abort sent -> autopilot acknowledged the abort command
    out: str

    def text(self) -> str:
        def f(x, fmt="{}"):
            return "-" if x is None else fmt.format(x)

        ratio = (f"{self.cover_steps / self.optimum:.2f}x" if self.cover_steps is not None and self.optimum
                 else "-")
        lines = [
            f"swarm simulation: {'OK' if self.ok else 'FAILED'} ({self.reason})",
            f"  drones {self.drones}, grid {self.grid[0]} x {self.grid[1]}, policy {self.policy}",
            f"  interest points: damaged buildings {len(self.truth_cells)}, found {len(self.found_cells)} cells "
            f"(true {self.true_positives}, false {self.false_positives}; buildings missed {self.missed}), "
            f"visited {len(self.visited_cells)}",
            f"  coverage phase: {f(self.cover_steps)} steps, {f(self.cover_seconds, '{:.1f}')} s "
            f"(max-min bound {f(self.maxmin_bound)}, tighter bound {f(self.tight_bound)}, "
            f"exact optimum {f(self.optimum)}; ratio to optimum {ratio})",
            f"  mission: {self.mission_seconds:.1f} s wall",
            f"  bus: {self.bus_messages} messages, {self.bus_bytes} bytes "
            f"({self.bus_bytes_per_s_per_drone:.0f} B/s per drone)",
            f"  waypoints outside the area: {self.waypoint_violations}",
            "  final states: " + ", ".join(f"{d}={s}" for d, s in sorted(self.final_states.items())),
            f"  output: {self.out} (report.json, trajectories.png, tlogs/, logs/)",
        ]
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


class Simulation:
    def __init__(self, opts: SimOptions) -> None:
        self.o = opts
        stamp = time.strftime("%Y%m%d-%H%M%S")
        self.out = Path(opts.out or f"runs/sim-{stamp}")
        self.procs: dict[str, subprocess.Popen] = {}
        self.cameras: list = []
        self.swarm = None
        self.broker = None
        self.tracks: dict[str, list[tuple[float, float, float]]] = {}
        self.bus_bytes = 0
        self.bus_messages = 0
        self.bus_by_kind: dict[str, tuple[int, int]] = {}
        self.statuses: dict = {}
        self.cpu: dict[str, float] = {}
        self.abort_sent: float | None = None

    # ------------------------------------------------------------------ scenario
    def build(self) -> None:
        from geo.mission import loads_mission
        from sitl_harness.scene import generate_scene

        o = self.o
        if o.drones < 1 or o.grid < 2 or o.cell_size <= 0:
            raise HarnessError("need >= 1 drone, a grid of >= 2 cells and a positive cell size")
        if o.speedup <= 0 or o.camera_fps <= 0:
            raise HarnessError("speedup and camera fps must be positive")
        side = o.grid * o.cell_size
        n_buildings = o.buildings if o.buildings is not None else max(o.damaged * 3, int(side * side / 1600))
        frac = min(1.0, o.damaged / max(n_buildings, 1))
        self.scene = generate_scene(o.seed, size_m=(side, side), centre=o.centre,
                                    n_buildings=n_buildings, damaged_fraction=frac)
        half = side / 2
        inset = half - 0.01  # 1 cm inside, so the area's grid has exactly o.grid cells a side
        corners = [self.scene.to_latlon(e, n) for e, n in ((-inset, -inset), (inset, -inset), (inset, inset), (-inset, inset))]
        self.corners = [(float(a), float(b)) for a, b in corners]
        hlat, hlon = self.scene.to_latlon(0.0, -half - 10.0)
        self.home = (float(hlat), float(hlon), 950.0)
        self.truth = []
        # the drones' grid is the mission file's: build it the same way
        self.grid = loads_mission(self.mission_toml([])).grid()
        if (self.grid.rows, self.grid.cols) != (o.grid, o.grid):
            raise RuntimeError(f"mission grid is {self.grid.rows} x {self.grid.cols}, expected {o.grid} x {o.grid}")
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

    def mission_toml(self, videos: list[str]) -> str:
        o = self.o
        poly = ", ".join(f"[{lat:.8f}, {lon:.8f}]" for lat, lon in self.corners)
        lines = [
            "[mission]", f'id = "sim-{o.seed}"', 'description = "swarm-companion simulation"', "",
            "[area]", f"polygon = [{poly}]", "",
            "[grid]", f"cell_size = {o.cell_size}", "rotation = 0.0", "",
            "[altitudes]", "transit = 40.0", "cover = 30.0", "layer_spacing = 3.0", "",
            "[speeds]", "transit = 8.0", "cover = 5.0", "",
            "[navigation]", f"acceptance_radius = {min(3.0, o.cell_size / 4):.1f}", "",
            "[home]", f"lat = {self.home[0]:.8f}", f"lon = {self.home[1]:.8f}", f"alt_amsl = {self.home[2]}", "",
            "[camera]", "width = 640", "height = 480", "hfov_deg = 90.0", "",
        ]
        for i in range(o.drones):
            lines += ["[[drones]]", f'id = "d{i + 1}"', f"sysid = {i + 1}"]
            if videos and videos[i]:
                lines.append(f'video = "{videos[i]}"')
            lines.append("")
        if not o.perception:
            for r, c in self.truth:
                lat, lon = self.grid.cell_center(r, c)
                lines += ["[[interest_points]]", f"lat = {lat:.8f}", f"lon = {lon:.8f}", 'label = "truth"', ""]
        return "\n".join(lines)

    def start_autopilots(self) -> list[str]:
        if self.o.autopilots:
            if len(self.o.autopilots) != self.o.drones:
                raise HarnessError(f"{len(self.o.autopilots)} autopilot endpoints for {self.o.drones} drones")
            return list(self.o.autopilots)
        from sitl_harness.mock_autopilot import MockSwarm

        homes = []
        for i in range(self.o.drones):
            # launch points spread along the area's southern edge, 10 m outside it
            e = (i + 0.5 - self.o.drones / 2) * self.o.grid * self.o.cell_size / self.o.drones
            lat, lon = self.scene.to_latlon(e, -self.o.grid * self.o.cell_size / 2 - 10.0)
            homes.append((float(lat), float(lon), self.home[2]))
        self.swarm = MockSwarm(self.o.drones, self.home, speedup=self.o.speedup, homes=homes,
                               tlog_dir=str(self.out / "tlogs"), seed=self.o.seed,
                               params={"WPNAV_SPEED": 500.0, "RTL_ALT": 1500.0})
        self.swarm.start()
        return [self.swarm.endpoint(i, "udp") for i in range(self.o.drones)]

    def start_cameras(self) -> list[str]:
        if self.swarm is None or not self.o.perception:
            return []
        from geo import Camera, Pose
        from sitl_harness.camera import SimCamera
        from sitl_harness.mjpeg import MjpegServer

        cam = Camera.from_fov(640, 480, 90.0)
        urls = []
        for i in range(self.o.drones):
            sim = SimCamera(self.scene, cam, seed=self.o.seed * 100 + i, drop_prob=0.01)

            def pose_at(i=i):
                st = self.swarm.state(i)
                height = max(st.alt_rel, 1.0)  # on the ground the camera sees the ground 1 m below it
                return Pose(st.lat, st.lon, height, st.roll, st.pitch, st.yaw), (st.vn, st.ve, st.vd), 0.0

            def frame(sim=sim, pose_at=pose_at):
                # rendered when the client asks: the frame shows the vehicle's pose at send
                # time, as a real camera's would (a render thread added up to a period of lag,
                # which at speed-up 4 put interest points a cell behind)
                pose, velocity, yaw_rate = pose_at()
                return sim.render(pose, velocity=velocity, yaw_rate=yaw_rate).image

            server = MjpegServer(frame, port=0, fps=self.o.camera_fps).start()
            self.cameras.append(server)
            urls.append(server.url)
        return urls

    async def start_broker(self) -> tuple[str, int]:
        if self.o.broker:
            host, _, port = self.o.broker.rpartition(":")
            return host or "127.0.0.1", int(port)
        from companion.bus import EmbeddedBroker

        port = free_port()
        self.broker = await EmbeddedBroker("127.0.0.1", port).start()
        return "127.0.0.1", port

    def write_configs(self, endpoints: list[str], host: str, port: int) -> list[Path]:
        paths = []
        for i in range(self.o.drones):
            p = self.out / f"d{i + 1}.toml"
            p.write_text("\n".join([
                "[drone]", f'id = "d{i + 1}"', 'mission = "mission.toml"', "",
                "[autopilot]", f'url = "{endpoints[i]}"', "connect_timeout = 30.0", "",
                "[bus]", f'host = "{host}"', f"port = {port}", f'mission = "sim-{self.o.seed}"', f'scheme = "{self.o.bus_scheme}"', "",
                "[planner]", f'policy = "{self.policy}"', f"tick_s = {max(0.05, 0.5 / self.o.speedup):.3f}", "",
                "[safety]", "peer_stale_s = 10.0", "",
            ]) + "\n")
            paths.append(p)
        return paths

    def spawn(self, drone: str, config: Path) -> None:
        logf = open(self.out / "logs" / f"{drone}.jsonl", "wb")  # noqa: SIM115 - owned by the process
        env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        self.procs[drone] = subprocess.Popen(
            [sys.executable, "-m", "swarm_companion.cli", "--log-format", "json", "run", "--config", str(config),
             "--exit-when-done"], stdout=logf, stderr=subprocess.STDOUT, env=env, start_new_session=True)

    # ------------------------------------------------------------------ running
    async def run(self) -> SimReport:
        from companion.bus import BusConfig, OperatorClient

        (self.out / "logs").mkdir(parents=True, exist_ok=True)
        self.build()
        t_wall0 = time.time()
        endpoints = self.start_autopilots()
        videos = self.start_cameras()
        mission_text = self.mission_toml(videos)
        (self.out / "mission.toml").write_text(mission_text)
        host, port = await self.start_broker()
        configs = self.write_configs(endpoints, host, port)
        for i, cfg in enumerate(configs):
            self.spawn(f"d{i + 1}", cfg)
        bus = BusConfig(host=host, port=port, mission=f"sim-{self.o.seed}")
        tap = asyncio.create_task(self._tap(host, port, bus.prefix))
        tracker = asyncio.create_task(self._track())
        reason, ok = "timeout", False
        try:
            async with OperatorClient(bus) as op:
                collect = asyncio.create_task(self._collect(op))
                await self._wait(lambda: len(self.statuses) >= self.o.drones, 120.0, "companions ready")
                await op.start(mission_text)
                t_start = time.time()
                log.info("mission started", extra={"drones": self.o.drones})
                faults = asyncio.create_task(self._faults(op, t_start))
                resend = asyncio.create_task(self._resend_start(op, mission_text))
                deadline = t_start + self.o.timeout_s
                while time.time() < deadline:
                    await asyncio.sleep(0.5)
                    alive = [d for d, p in self.procs.items() if p.poll() is None]
                    states = {d: self.statuses[d].status.state for d in self.statuses}
                    if not alive:
                        ok = all(s == "landed" for s in states.values())
                        reason = "every drone landed" if ok else "every companion exited"
                        break
                    if all(states.get(d) in ("landed", "failed") for d in alive):
                        ok = all(states.get(d) == "landed" for d in alive)
                        reason = "every drone landed" if ok else "a drone failed"
                        break
                await asyncio.sleep(0.5)  # the last status reports still on their way
                faults.cancel()
                resend.cancel()
                collect.cancel()
                mission_seconds = time.time() - t_start
        finally:
            tap.cancel()
            tracker.cancel()
            await self.stop()
        report = self.report(ok, reason, mission_seconds if "mission_seconds" in locals() else 0.0,
                             time.time() - t_wall0)
        (self.out / "report.json").write_text(json.dumps(asdict(report), indent=2, default=list))
        if self.o.plot:
            self.plot(report)
        return report

    async def _wait(self, cond, timeout: float, what: str) -> None:
        t0 = time.time()
        while not cond():
            if time.time() - t0 > timeout:
                raise TimeoutError(f"timed out waiting for {what}")
            dead = [d for d, p in self.procs.items() if p.poll() is not None]
            if dead:
                raise RuntimeError(f"companion {dead[0]} exited early (see {self.out}/logs/{dead[0]}.jsonl)")
            await asyncio.sleep(0.2)

    async def _resend_start(self, op, mission_text: str) -> None:
        """Commands are not retained: a drone whose subscription came up just after the start
        missed it. Re-send it to each drone still reporting idle (to that drone only)."""
        for _ in range(10):
            await asyncio.sleep(2.0)
            for drone, rep in list(self.statuses.items()):
                if rep.status.state == "idle":
                    log.info("start re-sent", extra={"drone": drone})
                    await op.start(mission_text, drones=drone)

    async def _collect(self, op) -> None:
        async for rep in op.status():
            self.statuses[rep.drone] = rep

    async def _tap(self, host: str, port: int, prefix: str) -> None:
        """Count every payload on the mission's topics (what the bus carried)."""
        import aiomqtt

        while True:
            try:
                async with aiomqtt.Client(host, port, identifier=f"sim-tap-{os.getpid()}") as client:
                    await client.subscribe(f"{prefix}/#", qos=0)
                    async for msg in client.messages:
                        size = len(msg.payload) if isinstance(msg.payload, (bytes, bytearray)) else 0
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
        while True:
            self.cpu.update(self._cpu_seconds())  # sampled: companions exit once landed
            if self.swarm is None:
                await asyncio.sleep(0.25)
                continue
            for i in range(self.o.drones):
                st = self.swarm.state(i)
                self.tracks.setdefault(f"d{i + 1}", []).append((time.time(), st.lat, st.lon))
            await asyncio.sleep(0.25)

    async def _faults(self, op, t_start: float) -> None:
        events = sorted((t, k) for k, t in (("kill", self.o.kill_drone_at), ("broker", self.o.restart_broker_at),
                                             ("abort", self.o.abort_at)) if t is not None)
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
                port = self.broker.port
                await self.broker.stop()
                await asyncio.sleep(1.0)
                from companion.bus import EmbeddedBroker

                self.broker = await EmbeddedBroker("127.0.0.1", port).start()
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
        if self.broker is not None:
            await self.broker.stop()

    # ------------------------------------------------------------------ report
    def _events(self) -> list[dict]:
        events = []
        for path in sorted((self.out / "logs").glob("*.jsonl")):
            for line in path.read_text(errors="replace").splitlines():
                if line.startswith("{"):
                    with contextlib.suppress(json.JSONDecodeError):
                        events.append(json.loads(line))
        return events

    def report(self, ok: bool, reason: str, mission_seconds: float, wall: float) -> SimReport:
        from world.bounds import maxmin_bound
        from world.core import Instance
        from world.optimum import optimal_plan

        ev = self._events()
        found = sorted({tuple(e["cell"]) for e in ev if e.get("msg") == "point found"}
                       | ({tuple(c) for c in self.truth} if not self.o.perception else set()))
        visited = sorted({tuple(e["cell"]) for e in ev if e.get("msg") == "point visited"})
        starts = {e["drone"]: e for e in ev if e.get("msg") == "coverage phase"}
        completes = [e for e in ev if e.get("msg") == "coverage complete"]
        violations = sum(1 for e in ev if e.get("msg") == "unsafe target refused")
        truth = {tuple(c) for c in self.truth}
        covered = set().union(*(cells for _, cells in self.damaged)) | truth
        tp = len(set(found) & covered)
        missed = sum(1 for c, cells in self.damaged if not (cells | {c}) & set(found))
        unvisited_buildings = sum(1 for c, cells in self.damaged if not (cells | {c}) & set(visited))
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
            abort = {e["drone"]: round(e["ts"] - self.abort_sent, 4) for e in ev
                     if e.get("msg") == "abort commanded" and e.get("reason") == "operator abort"}
        latency: dict[str, dict[str, float]] = {}
        for e in ev:
            if e.get("msg") == "waypoint" and "latency_ms" in e:
                latency.setdefault(e["drone"], []).append(e["latency_ms"])
        import numpy as np

        latency = {d: {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "n": len(v)}
                   for d, v in sorted(latency.items())}
        return SimReport(
            ok=ok and missed == 0 and unvisited_buildings == 0 and set(found) <= set(visited),
            reason=reason if not ok or set(found) <= set(visited) else "some found points were not visited",
            drones=self.o.drones, grid=(self.grid.rows, self.grid.cols), policy=self.policy,
            truth_cells=sorted(truth), found_cells=found, visited_cells=visited,
            true_positives=tp, false_positives=len(set(found) - covered), missed=missed,
            cover_steps=cover_steps, cover_seconds=cover_seconds, mission_seconds=mission_seconds,
            maxmin_bound=bound, tight_bound=tight, optimum=opt, bus_bytes=self.bus_bytes,
            bus_messages=self.bus_messages, bus_by_kind=dict(sorted(self.bus_by_kind.items())),
            bus_bytes_per_s_per_drone=self.bus_bytes / max(wall, 1e-9) / self.o.drones,
            final_states=final, waypoint_violations=violations, decision_latency_ms=latency,
            cpu_s=dict(self.cpu), abort_latency_s=abort, out=str(self.out))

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
            e_n = [g.to_local(p[1], p[2]) for p in pts]
            xs = [en[0] / g.cell_size + g.cols / 2 for en in e_n]
            ys = [en[1] / g.cell_size + g.rows / 2 for en in e_n]
            ax.plot(xs, ys, lw=1.2, label=d)
            if xs:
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
        ax.set_title(f"{report.drones} drones, {g.rows}x{g.cols}: found (triangles; green = visited), "
                     "truth (squares)", fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
        fig.savefig(self.out / "trajectories.png", dpi=110, bbox_inches="tight")
        plt.close(fig)


def run_simulation(opts: SimOptions) -> SimReport:
    return asyncio.run(Simulation(opts).run())
