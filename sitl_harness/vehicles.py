"""What the simulation knows about each vehicle, from the vehicle itself (never from a companion).

The report's verdict has to be true whatever the companions say: a companion that dies
or lies cannot make a vehicle look landed. So the simulation keeps its own view of every
autopilot:

* a mock autopilot: its simulated truth (``MockSwarm.state(i)``, a ``VehicleState``);
* a real one (``sim --autopilot URL``, e.g. ArduPilot SITL): the telemetry the simulation
  reads itself over MAVLink. ``MavlinkRelay`` sits between the autopilot and the companion,
  as MAVProxy or mavlink-router would: it forwards every packet both ways unchanged
  (signed packets stay signed), records both directions to a .tlog, and decodes the
  autopilot's HEARTBEAT, GLOBAL_POSITION_INT, ATTITUDE, SYS_STATUS and EXTENDED_SYS_STATE
  into a ``VehicleView``. It never sends a HEARTBEAT of its own, so an autopilot's GCS
  failsafe still sees the companion's heartbeats stop when the companion dies.

``VehicleView`` is one snapshot; ``vehicle_problem`` says what is wrong with a vehicle at
the end of a mission (None: disarmed on the ground); ``cells_entered`` turns a track into
the grid cells it physically entered.
"""

from __future__ import annotations

import contextlib
import logging
import math
import select
import socket
import struct
import threading
import time
from dataclasses import asdict, dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

log = logging.getLogger("sitl_harness.vehicles")

#: Below this height above home a disarmed vehicle counts as on the ground.
GROUND_M = 1.0
#: Track points at least this high above home count as flying over a cell.
AIRBORNE_M = 1.0
PREARM_CHECK = mavlink.MAV_SYS_STATUS_PREARM_CHECK  # MAV_SYS_STATUS_PREARM_CHECK
LANDED_ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND  # MAV_LANDED_STATE_ON_GROUND


@dataclass(frozen=True)
class VehicleView:
    """One vehicle as its autopilot reports it (or, for the mock, as it is)."""

    source: str  # "mock" (simulated truth) or "telemetry" (read by the simulation over MAVLink)
    lat: float = math.nan
    lon: float = math.nan
    alt_rel: float = math.nan  # metres above home
    armed: bool = False
    mode: str = ""
    landed: bool | None = None  # the autopilot's own landed state, when it reports one
    armable: bool | None = None  # pre-arm checks pass in the current mode (None: not reported yet)
    position_ok: bool | None = None  # a position estimate to fly GUIDED with (None: not reported)
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    vn: float = 0.0
    ve: float = 0.0
    vd: float = 0.0
    age_s: float | None = None  # wall seconds since the last telemetry (None: never any; mock: 0)
    sysid: int | None = None

    @property
    def has_position(self) -> bool:
        return math.isfinite(self.lat) and math.isfinite(self.lon)

    @property
    def on_ground(self) -> bool:
        if self.landed is not None:
            return self.landed
        return math.isfinite(self.alt_rel) and self.alt_rel < GROUND_M

    def describe(self) -> str:
        """``armed in GUIDED at 36.0 m`` / ``disarmed on the ground (LAND)``."""
        if self.age_s is None:
            return "no telemetry from its autopilot"
        where = "on the ground" if self.on_ground else f"at {self.alt_rel:.1f} m"
        text = f"{'armed' if self.armed else 'disarmed'} in {self.mode or '?'} {where}"
        if self.source == "telemetry" and self.age_s > 5.0:
            text += f" (telemetry {self.age_s:.0f} s old)"
        return text

    def to_dict(self) -> dict:
        d = asdict(self)
        d["on_ground"] = self.on_ground
        d["state"] = self.describe()
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()
        }


def view_of_state(st, position_ok: bool | None = None) -> VehicleView:
    """A mock's ``VehicleState`` (simulated truth) as a VehicleView."""
    return VehicleView(
        position_ok=position_ok,
        source="mock",
        lat=st.lat,
        lon=st.lon,
        alt_rel=st.alt_rel,
        armed=st.armed,
        mode=st.mode,
        landed=bool(st.landed),
        armable=getattr(st, "armable", True),
        roll=st.roll,
        pitch=st.pitch,
        yaw=st.yaw,
        vn=st.vn,
        ve=st.ve,
        vd=st.vd,
        age_s=0.0,
        sysid=st.sysid,
    )


def vehicle_problem(v: VehicleView, stale_s: float = 10.0) -> str | None:
    """What is wrong with a vehicle at the end of a mission; None if it is disarmed on the
    ground (by its autopilot's own state)."""
    if v.age_s is None:
        return "no telemetry from its autopilot"
    if v.age_s > stale_s:
        return f"telemetry lost {v.age_s:.0f} s ago; last seen {v.describe()}"
    if v.armed or not v.on_ground:
        return v.describe()
    return None


def cells_entered(grid, track, airborne_m: float = AIRBORNE_M) -> set[tuple[int, int]]:
    """Grid cells a track (``(t, lat, lon, alt_rel)`` samples) physically flew over.

    Consecutive airborne samples are joined by straight segments sampled every quarter
    cell, so a fast vehicle between two samples still enters the cells it crossed."""
    import numpy as np

    if len(track) == 0:
        return set()
    pts = np.asarray([(p[1], p[2], p[3]) for p in track], dtype=float)
    x, y = grid.to_grid_xy(pts[:, 0], pts[:, 1])
    x, y = np.atleast_1d(x) / grid.cell_size, np.atleast_1d(y) / grid.cell_size
    up = np.isfinite(x) & np.isfinite(y) & (pts[:, 2] >= airborne_m)
    xs, ys = [x[up]], [y[up]]
    both = up[:-1] & up[1:]
    for k in np.flatnonzero(both):
        n = int(math.ceil(4 * math.hypot(x[k + 1] - x[k], y[k + 1] - y[k])))
        if n > 1:
            f = np.linspace(0.0, 1.0, n + 1)[1:-1]
            xs.append(x[k] + f * (x[k + 1] - x[k]))
            ys.append(y[k] + f * (y[k + 1] - y[k]))
    cx, cy = np.floor(np.concatenate(xs)).astype(int), np.floor(np.concatenate(ys)).astype(int)
    ok = (cx >= 0) & (cx < grid.cols) & (cy >= 0) & (cy < grid.rows)
    return {(int(r), int(c)) for r, c in zip(cy[ok], cx[ok], strict=True)}


class MavlinkRelay:
    """Forward one autopilot link to one companion, reading and recording it on the way.

    ``start()`` opens `url` (any connection string companion.autopilot accepts) and a UDP
    socket on loopback; the companion connects to ``endpoint`` (``udpout:127.0.0.1:PORT``).
    One thread moves the packets; ``view()`` is the latest telemetry.
    """

    def __init__(self, url: str, tlog_path: str | None = None, name: str = "") -> None:
        self.url = url
        self.name = name or url
        self.tlog_path = tlog_path
        self.tlog_errors = 0
        self.forwarded = [0, 0]  # packets autopilot -> companion, companion -> autopilot
        self._lock = threading.Lock()
        self._fields: dict = {}
        self._last: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn = None
        self._sock: socket.socket | None = None
        self._client: tuple[str, int] | None = None
        self._tlog = None
        self._parser = None
        self.sysid: int | None = None

    @property
    def endpoint(self) -> str:
        assert self._sock is not None, "start() first"
        return f"udpout:127.0.0.1:{self._sock.getsockname()[1]}"

    def start(self) -> MavlinkRelay:
        from companion.autopilot.connection import mavlink2, open_mavfile, parse

        mavutil = mavlink2()
        self._conn = open_mavfile(parse(self.url), 255, 190)  # never sends: the ids are unused
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.setblocking(False)
        self._parser = mavutil.mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        if self.tlog_path:
            try:
                self._tlog = open(self.tlog_path, "wb")  # noqa: SIM115 - closed in stop()
            except OSError as exc:
                self._tlog_failed(exc)
        self._thread = threading.Thread(target=self._run, name=f"relay-{self.name}", daemon=True)
        self._thread.start()
        return self

    def request_streams(self, hz: int = 4) -> None:
        """Ask for the position/status streams as a ground station would (the companion
        asks again for what it needs); used before any companion is connected."""
        conn = self._conn
        if conn is None:
            return
        m = conn.mav
        for stream in (
            2,
            6,
            10,
            12,
        ):  # EXTENDED_STATUS, POSITION, EXTRA1, EXTRA3 (ArduPilot's SRx groups)
            with contextlib.suppress(OSError):
                conn.write(m.request_data_stream_encode(self.sysid or 0, 0, stream, hz, 1).pack(m))

    def view(self) -> VehicleView:
        with self._lock:
            age = None if self._last is None else time.monotonic() - self._last
            return VehicleView(source="telemetry", age_s=age, sysid=self.sysid, **self._fields)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for closer in (self._conn, self._sock):
            if closer is not None:
                with contextlib.suppress(Exception):
                    closer.close()
        self._conn = self._sock = None
        tlog, self._tlog = self._tlog, None
        if tlog is not None:
            try:
                tlog.close()
            except OSError as exc:
                self._tlog_failed(exc)

    # ------------------------------------------------------------------ thread
    def _run(self) -> None:
        conn, sock = self._conn, self._sock
        fds = [f for f in (getattr(conn, "fd", None), sock.fileno()) if f is not None]
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(fds, [], [], 0.05)
            except (OSError, ValueError):
                break
            try:
                self._from_autopilot()
                if sock.fileno() in ready:
                    self._from_companion()
            except Exception:  # noqa: BLE001 - one bad packet must not stop the relay
                log.exception("relay error", extra={"relay": self.name})

    def _from_autopilot(self) -> None:
        while True:
            msg = self._conn.recv_msg()
            if msg is None:
                return
            if msg.get_type() == "BAD_DATA":
                continue
            buf = msg.get_msgbuf()
            if self._client is not None:
                with contextlib.suppress(OSError):
                    self._sock.sendto(buf, self._client)
                    self.forwarded[0] += 1
            self._record(buf)
            self._observe(msg)

    def _from_companion(self) -> None:
        while True:
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            self._client = addr
            with contextlib.suppress(OSError):
                self._conn.write(data)
                self.forwarded[1] += 1
            for msg in self._parser.parse_buffer(data) or ():
                if msg.get_type() != "BAD_DATA":
                    self._record(msg.get_msgbuf())

    def _record(self, buf: bytes) -> None:
        if self._tlog is None:
            return
        try:
            self._tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(buf))
        except OSError as exc:
            tlog, self._tlog = self._tlog, None
            self._tlog_failed(exc)
            with contextlib.suppress(OSError):
                tlog.close()

    def _tlog_failed(self, exc: OSError) -> None:
        self.tlog_errors += 1
        log.error(
            "relay tlog stopped: cannot write", extra={"path": self.tlog_path, "error": str(exc)}
        )

    def _observe(self, msg) -> None:
        from pymavlink import mavutil

        kind = msg.get_type()
        if msg.get_srcComponent() != 1:  # MAV_COMP_ID_AUTOPILOT1
            return
        f: dict = {}
        if kind == "HEARTBEAT":
            if msg.type in (6, 18):  # GCS, onboard controller: not a vehicle
                return
            self.sysid = msg.get_srcSystem()
            f = {"armed": bool(msg.base_mode & 128), "mode": mavutil.mode_string_v10(msg)}
        elif kind == "GLOBAL_POSITION_INT":
            f = {
                "lat": msg.lat / 1e7,
                "lon": msg.lon / 1e7,
                "alt_rel": msg.relative_alt / 1000.0,
                "vn": msg.vx / 100.0,
                "ve": msg.vy / 100.0,
                "vd": msg.vz / 100.0,
            }
        elif kind == "ATTITUDE":
            f = {"roll": msg.roll, "pitch": msg.pitch, "yaw": msg.yaw}
        elif kind == "SYS_STATUS":
            if msg.onboard_control_sensors_present & PREARM_CHECK:
                f = {"armable": bool(msg.onboard_control_sensors_health & PREARM_CHECK)}
        elif (
            kind == "EKF_STATUS_REPORT"
        ):  # ArduPilot: horizontal absolute position, not constant-position mode
            f = {"position_ok": bool(msg.flags & 16) and not msg.flags & 128}
        elif kind == "EXTENDED_SYS_STATE":
            if msg.landed_state:  # 0: undefined
                f = {"landed": msg.landed_state == LANDED_ON_GROUND}
        with self._lock:
            self._fields.update(f)
            self._last = time.monotonic()
