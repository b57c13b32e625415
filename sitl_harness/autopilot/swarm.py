"""MockSwarm: N mock vehicles served by one background thread.

One ``selectors`` loop reads every vehicle's UDP and TCP sockets and answers at once;
a fixed-rate tick (``rate_hz``, wall clock) advances the simulation by
``speedup x`` the elapsed wall time and sends the telemetry that is due. Streams are
capped at one message per tick each, so at high speedups raise ``rate_hz`` if you need
every simulated sample.
"""

from __future__ import annotations

import logging
import math
import os
import selectors
import threading
import time
from collections.abc import Sequence

from sitl_harness.autopilot.faults import Faults
from sitl_harness.autopilot.link import Counters
from sitl_harness.autopilot.vehicle import MockVehicle, VehicleState
from sitl_harness.autopilot.warmup import Warmup

log = logging.getLogger("sitl_harness.autopilot")

EARTH_RADIUS_M = 6378137.0
MAX_TICK_S = 0.25  # a stall longer than this (wall) is not replayed as one huge step


def _spaced_home(home: tuple[float, float, float], east_m: float) -> tuple[float, float, float]:
    lat, lon, alt = home
    return lat, lon + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat)))), alt


class MockSwarm:
    """Several ArduCopter-like mock vehicles speaking MAVLink 2 on loopback.

    Vehicle ``i`` has system id ``sysid_base + i`` and its home ``spacing_m * i`` metres
    east of `home` (or ``homes[i]``). Ports are ephemeral unless `base_port` is given:
    then vehicle ``i`` listens on UDP ``base_port + 10 i`` and TCP ``base_port + 10 i + 1``.
    `signing_keys` is one 32-byte key for all, or one key (or None) per vehicle.
    `params` overrides ArduCopter parameters on every vehicle (e.g. ``{"DISARM_DELAY": 0}``).
    `tlog_dir`, when given, gets one ``vehicle_<sysid>.tlog`` per vehicle.
    `warmup` makes every vehicle (and every reboot) start cold, as a real autopilot:
    ``True`` is the measured ArduCopter 4.7 profile (``Warmup.arducopter()``: fix ~10 s,
    home ~18 s, armable ~40 s after boot), or give a ``Warmup``. Default: ready at once.
    `gps_lock_s` > 0 is the older shorthand ``Warmup.gps_lock(gps_lock_s)``: no fix for that
    long (simulated s), home set at the first fix; until then arming is refused.
    """

    def __init__(
        self,
        count: int = 3,
        home: tuple[float, float, float] = (47.397742, 8.545594, 488.0),
        speedup: float = 1.0,
        signing_keys: bytes | Sequence[bytes | None] | None = None,
        *,
        homes: Sequence[tuple[float, float, float]] | None = None,
        spacing_m: float = 5.0,
        host: str = "127.0.0.1",
        base_port: int | None = None,
        sysid_base: int = 1,
        rate_hz: float = 50.0,
        params: dict[str, float] | None = None,
        tlog_dir: str | None = None,
        seed: int = 0,
        gps_lock_s: float = 0.0,
        warmup: Warmup | bool | None = None,
    ) -> None:
        if not isinstance(count, int) or not 1 <= count <= 250:
            raise ValueError(f"count must be an integer in 1..250, got {count!r}")
        if not (
            isinstance(speedup, (int, float)) and math.isfinite(speedup) and 0 < speedup <= 1000
        ):
            raise ValueError(f"speedup must be in (0, 1000], got {speedup!r}")
        if not (isinstance(rate_hz, (int, float)) and 1 <= rate_hz <= 1000):
            raise ValueError(f"rate_hz must be in [1, 1000], got {rate_hz!r}")
        if not 1 <= sysid_base <= 255 - count + 1:
            raise ValueError("system ids must fit in 1..255")
        if homes is not None and len(homes) != count:
            raise ValueError("homes must give one home per vehicle")
        profile = Warmup.of(warmup, gps_lock_s)
        if isinstance(signing_keys, (bytes, bytearray)):
            keys: list[bytes | None] = [bytes(signing_keys)] * count
        elif signing_keys is None:
            keys = [None] * count
        else:
            keys = [None if k is None else bytes(k) for k in signing_keys]
            if len(keys) != count:
                raise ValueError("signing_keys must give one key (or None) per vehicle")
        self.speedup = float(speedup)
        self.rate_hz = float(rate_hz)
        self._lock = threading.RLock()
        self._sim_time = 0.0
        self._wall_last: float | None = None
        self._selector = selectors.DefaultSelector()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False
        self.errors = 0  # internal errors caught and logged by the loop (0 unless there is a bug)
        self.vehicles: list[MockVehicle] = []
        try:
            for i in range(count):
                vhome = homes[i] if homes is not None else _spaced_home(home, spacing_m * i)
                udp, tcp = (
                    (0, 0) if base_port is None else (base_port + 10 * i, base_port + 10 * i + 1)
                )
                v = MockVehicle(
                    sysid_base + i,
                    vhome,
                    self.sim_time,
                    self._lock,
                    host,
                    udp,
                    tcp,
                    keys[i],
                    params,
                    seed,
                    warmup=profile,
                )
                v.link.register(self._selector)
                self.vehicles.append(v)
        except Exception:
            self._close_all()
            raise
        if tlog_dir is not None:
            os.makedirs(tlog_dir, exist_ok=True)
            for v in self.vehicles:
                v.link.start_tlog(os.path.join(tlog_dir, f"vehicle_{v.sysid}.tlog"))

    # ------------------------------------------------------------------ public API
    def sim_time(self) -> float:
        """Simulated seconds since the swarm was created."""
        return self._sim_time

    def start(self) -> MockSwarm:
        """Start the background thread (idempotent); returns self."""
        if self._closed:
            raise RuntimeError("this MockSwarm was stopped; make a new one")
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="mock-autopilots", daemon=True)
            self._thread.start()
            log.info(
                "mock swarm started", extra={"count": len(self.vehicles), "speedup": self.speedup}
            )
        return self

    def stop(self) -> None:
        """Stop the thread and close every socket and log (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._close_all()

    def __enter__(self) -> MockSwarm:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def endpoint(self, i: int, kind: str = "udp", scheme: str = "pymavlink") -> str:
        """Connection string for vehicle `i`.

        pymavlink style: ``udpout:127.0.0.1:PORT`` / ``tcp:127.0.0.1:PORT``;
        ``scheme="mavsdk"``: ``udpout://127.0.0.1:PORT`` / ``tcpout://127.0.0.1:PORT``.
        """
        v = self.vehicles[i]
        if kind not in ("udp", "tcp") or scheme not in ("pymavlink", "mavsdk"):
            raise ValueError("kind is 'udp' or 'tcp'; scheme is 'pymavlink' or 'mavsdk'")
        port = v.udp_port if kind == "udp" else v.tcp_port
        prefix = {"udp": "udpout", "tcp": "tcp" if scheme == "pymavlink" else "tcpout"}[kind]
        sep = "://" if scheme == "mavsdk" else ":"
        return f"{prefix}{sep}{v.link.host}:{port}"

    def faults(self, i: int) -> Faults:
        """Fault injection for vehicle `i`."""
        return self.vehicles[i].faults

    def counters(self, i: int) -> Counters:
        """Input/output counters of vehicle `i` (live object)."""
        return self.vehicles[i].counters

    def state(self, i: int) -> VehicleState:
        """Simulated truth of vehicle `i`."""
        return self.vehicles[i].state()

    def stream_intervals(self, i: int) -> list[dict[int, float]]:
        """Vehicle `i`'s stream intervals (message id -> simulated seconds), one dict per peer."""
        with self._lock:
            return [dict(p.streams.intervals) for p in self.vehicles[i].link.peers.values()]

    def set_param(self, i: int, name: str, value: float) -> None:
        """Set a parameter directly (as if from a GCS)."""
        with self._lock:
            if not self.vehicles[i].set_param(name, value):
                raise ValueError(f"cannot set {name}={value!r}")

    def start_tlog(self, i: int, path: str) -> None:
        """Write vehicle `i`'s traffic (both directions) to a .tlog file."""
        with self._lock:
            self.vehicles[i].link.start_tlog(path)

    def stop_tlog(self, i: int) -> None:
        with self._lock:
            self.vehicles[i].link.stop_tlog()

    # ------------------------------------------------------------------ loop
    def step(self, wall_dt: float) -> None:
        """Advance every vehicle by `wall_dt` wall seconds (x speedup); used by the loop."""
        with self._lock:
            self._sim_time += min(wall_dt, MAX_TICK_S) * self.speedup
            for v in self.vehicles:
                try:
                    v.step(self._sim_time)
                except Exception:  # a bug in one vehicle must not stop the others
                    self.errors += 1
                    log.exception("vehicle step failed", extra={"sysid": v.sysid})

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        last = time.monotonic()
        next_tick = last + period
        while not self._stop.is_set():
            timeout = max(0.0, next_tick - time.monotonic())
            try:
                events = self._selector.select(timeout)
            except OSError:  # a socket closed under us during stop()
                break
            if events:
                with self._lock:
                    touched = set()
                    for key, _ in events:
                        link, what = key.data
                        try:
                            link.on_event(
                                what, key.fileobj if what == "tcp" else None, self._sim_time
                            )
                        except Exception:  # never let one socket stop the loop
                            self.errors += 1
                            log.exception("socket event failed", extra={"sysid": link.sysid})
                        touched.add(link.sysid)
                    for v in self.vehicles:
                        if v.sysid in touched and not v.faults.silent(self._sim_time):
                            v.process_input()
            now = time.monotonic()
            if now >= next_tick:
                self.step(now - last)
                last = now
                next_tick += period
                if next_tick < now:  # fell behind: do not try to catch up
                    next_tick = now + period

    def _close_all(self) -> None:
        with self._lock:
            self._closed = True
            for v in self.vehicles:
                v.link.close()
            try:
                self._selector.close()
            except Exception:  # noqa: BLE001 - closing twice is fine
                pass
