"""The live-swarm benchmark (issue 16): the whole `swarm-companion sim` over a matrix of runs.

Each run flies one simulated mission (sitl_harness.sim.Simulation) in its own worker
process, while this process samples every companion's memory (VmRSS / VmHWM from
/proc) and CPU. Per run it reports:

* the coverage steps against the exact optimum on the points (or the subset-3 bound
  where the optimum is out of reach: more than 12 points), and the run's verdict;
* the spread of the drones' coverage start: the sim's own (first cover:* status of each
  drone, "entry") and first to last "coverage phase" log line ("phase": with perception
  on, the end of each drone's survey);
* how long the start took to be accepted: operator start sent -> each drone's state
  machine leaving idle on it ("mission state", event "start"; max and p50 over the drones),
  and to be received (its "operator command" line, action start: the bus's part of it);
* decision latency p50 / p99 over every "waypoint" log line of every drone;
* bus bytes (peer traffic vs operator status + commands) and bytes per drone;
* CPU seconds and peak RSS per companion, and of the harness process (mock autopilots,
  embedded broker, operator, cameras);
* the companions' link health: "link lost" lines (no heartbeat from the autopilot for 3 s)
  and stream requests (SET_MESSAGE_INTERVAL) refused or timed out, summed over the drones;
* the nice levels the companions ran below the harness (the sim's companion_nice_for) and
  the machine's 1-minute load average over the run (mean and max of the samples), since
  other work on the machine shares its cores.

The matrix (the issue's), each with DDQN (``auto``: the shipped DDQN for the grid) and
``bottleneck`` side by side:

    default  5 drones, 10 x 10, 5 damaged buildings, perception on      seeds 0-19
    d20      20 drones, 32 x 32, 40 damaged buildings, known points     seeds 0-4
    d50      50 drones, the d20 scene (same points per seed)            seeds 0-2
    d100     100 drones, the d20 scene                                  seeds 0-2

    python bench/bench_live.py                                     # the whole matrix (hours)
    nice -n 10 python bench/bench_live.py --only default --seeds 0-4
    python bench/bench_live.py --only d20,d50 --seeds 0 --policies bottleneck --json live.json

A run that fails (the sim's verdict, a crash, a timeout) is a row with its reason, never
the end of the benchmark. Every run's folder (report.json, logs/, sim.log) is kept under
``--out``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: name -> (SimOptions fields, default seeds)
MATRIX: dict[str, tuple[dict, range]] = {
    "default": ({"drones": 5, "grid": 10, "damaged": 5, "perception": True}, range(20)),
    "d20": ({"drones": 20, "grid": 32, "damaged": 40, "perception": False}, range(5)),
    "d50": ({"drones": 50, "grid": 32, "damaged": 40, "perception": False}, range(3)),
    "d100": ({"drones": 100, "grid": 32, "damaged": 40, "perception": False}, range(3)),
}
POLICIES = ("auto", "bottleneck")
OPERATOR_KINDS = ("drones/status", "ops/command")  # the rest of the bus is peer traffic


def _received_start(e: dict) -> bool:
    """The companion's log line once a start reached it over the bus."""
    return e.get("msg") == "operator command" and e.get("action") == "start"


def _accepted_start(e: dict) -> bool:
    """The companion's log line once it accepted a start: its state machine left idle."""
    return e.get("msg") == "mission state" and e.get("event") == "start"


@dataclass
class Row:
    config: str
    seed: int
    policy: str
    drones: int
    ok: bool = False
    reason: str = ""
    error: str = ""
    policy_used: str = ""
    points: int = 0
    cover_steps: int | None = None
    optimum: int | None = None
    tight_bound: int | None = None
    ratio: float | None = None  # cover steps / (optimum, else subset-3 bound)
    ratio_to: str = ""  # "optimum" or "bound"
    start_spread_s: float | None = None  # from the companions' "coverage phase" lines
    cover_entry_spread_s: float | None = None  # the sim's own figure (first cover:* status)
    broker: str = ""  # which broker carried the bus (the sim's report, when it says)
    confirm_max_s: float | None = None
    confirm_p50_s: float | None = None
    confirmed: int = 0
    received_max_s: float | None = None  # start sent -> its "operator command" line, max
    received: int = 0
    latency_p50_ms: float | None = None
    latency_p99_ms: float | None = None
    latency_n: int = 0
    bus_peer_bytes: int = 0
    bus_operator_bytes: int = 0
    bus_by_kind: dict = field(default_factory=dict)
    cpu_s_per_companion: float | None = None
    rss_mb_per_companion: float | None = None  # mean over the companions of their peak RSS
    rss_mb_max: float | None = None
    harness_cpu_s: float | None = None
    harness_rss_mb: float | None = None
    link_lost: int = 0  # "link lost" lines, all drones
    streams_refused: int = 0  # SET_MESSAGE_INTERVAL refused or timed out, all drones
    companion_nice: int | None = None
    load_mean: float | None = None  # the machine's 1-min load average over the run
    load_max: float | None = None
    wall_s: float = 0.0
    out: str = ""


# ---------------------------------------------------------------------------- /proc
def _proc_status(pid: int) -> dict[str, int]:
    """VmRSS / VmHWM of a process in kB ({} when it is gone)."""
    out = {}
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            key, _, val = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                out[key] = int(val.split()[0])
    return out


def _cpu_s(pid: int) -> float | None:
    with contextlib.suppress(OSError, IndexError, ValueError):
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return None


def _config_of(pid: int) -> str | None:
    """The --config of a companion process (None: not one, or gone)."""
    with contextlib.suppress(OSError, IndexError, ValueError):
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        if b"swarm_companion.cli" in argv and b"run" in argv:
            return argv[argv.index(b"--config") + 1].decode()
    return None


def _children(ppid: int) -> dict[int, str]:
    """pid -> --config of the companion processes whose parent is `ppid`."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        with contextlib.suppress(OSError, IndexError):
            if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) != ppid:
                continue
            config = _config_of(int(d.name))
            if config is not None:
                out[int(d.name)] = config
    return out


class Sampler:
    """Peak RSS and last CPU of the worker and of its companions, sampled once a second."""

    def __init__(self, worker: int) -> None:
        self.worker = worker
        self.drones: dict[int, str] = {}
        self.peak_kb: dict[str, int] = {}
        self.cpu: dict[str, float] = {}
        self.harness_peak_kb = 0
        self.harness_cpu: float | None = None
        self.load: list[float] = []  # 1-min load average, one a sample

    def sample(self) -> None:
        self.load.append(os.getloadavg()[0])
        self.drones.update(_children(self.worker))
        for pid, config in self.drones.items():
            drone = Path(config).stem
            st = _proc_status(pid)
            if st:
                self.peak_kb[drone] = max(self.peak_kb.get(drone, 0), st.get("VmHWM", 0))
            cpu = _cpu_s(pid)
            if cpu is not None:
                self.cpu[drone] = cpu
        st = _proc_status(self.worker)
        self.harness_peak_kb = max(self.harness_peak_kb, st.get("VmHWM", 0))
        cpu = _cpu_s(self.worker)
        if cpu is not None:
            self.harness_cpu = cpu

    def kill_companions(self) -> None:
        """Kill the companions still running (checked by their command line: a pid that
        has exited may have been reused)."""
        for pid, config in self.drones.items():
            if _config_of(pid) == config:
                with contextlib.suppress(OSError):
                    os.killpg(pid, signal.SIGKILL)


# ---------------------------------------------------------------------------- a run
def _events(out: Path) -> list[dict]:
    events = []
    for path in sorted((out / "logs").glob("*.jsonl")):
        for line in path.read_text(errors="replace").splitlines():
            if line.startswith("{"):
                with contextlib.suppress(json.JSONDecodeError):
                    events.append(json.loads(line))
    return events


def _pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    import numpy as np

    return round(float(np.percentile(values, q)), 2)


def summarise(row: Row, report: dict, t_start: float | None, out: Path) -> None:
    """Fill `row` from the sim's report and the companions' logs."""
    row.ok, row.reason = bool(report.get("ok")), str(report.get("reason", ""))
    row.error = row.error or str(report.get("error", ""))
    row.policy_used = str(report.get("policy", ""))
    row.points = len(report.get("found_cells") or [])
    row.cover_steps = report.get("cover_steps")
    row.optimum, row.tight_bound = report.get("optimum"), report.get("tight_bound")
    ref, row.ratio_to = (row.optimum, "optimum") if row.optimum else (row.tight_bound, "bound")
    if row.cover_steps is not None and ref:
        row.ratio = round(row.cover_steps / ref, 3)
    row.cover_entry_spread_s = report.get("cover_entry_spread_s")
    row.broker = str(report.get("broker", ""))
    ev = _events(out)
    starts = {e["drone"]: e["ts"] for e in ev if e.get("msg") == "coverage phase"}
    if starts:
        row.start_spread_s = round(max(starts.values()) - min(starts.values()), 2)
    if t_start is not None:
        confirm: dict[str, float] = {}
        received: dict[str, float] = {}
        for e in ev:
            if e.get("ts", 0) >= t_start:
                for seen, is_it in ((confirm, _accepted_start), (received, _received_start)):
                    if is_it(e):
                        seen.setdefault(e["drone"], e["ts"] - t_start)
        row.received = len(received)
        if received:
            row.received_max_s = round(max(received.values()), 3)
        row.confirmed = len(confirm)
        if confirm:
            row.confirm_max_s = round(max(confirm.values()), 3)
            row.confirm_p50_s = round(statistics.median(confirm.values()), 3)
    lat = [e["latency_ms"] for e in ev if e.get("msg") == "waypoint" and "latency_ms" in e]
    row.latency_p50_ms, row.latency_p99_ms, row.latency_n = _pct(lat, 50), _pct(lat, 99), len(lat)
    row.link_lost = sum(1 for e in ev if e.get("msg") == "link lost")
    row.streams_refused = sum(
        1 for e in ev if str(e.get("msg", "")).startswith("SET_MESSAGE_INTERVAL refused")
    )
    row.companion_nice = report.get("companion_nice")
    row.bus_by_kind = report.get("bus_by_kind") or {}
    for kind, (_, size) in row.bus_by_kind.items():
        if kind in OPERATOR_KINDS:
            row.bus_operator_bytes += size
        else:
            row.bus_peer_bytes += size


def _folder(config: str, seed: int, policy: str) -> str:
    return f"{config}-s{seed}-{policy.replace('/', '_')}"


def run_one(
    config: str, seed: int, policy: str, opts: dict, root: Path, timeout: float, speedup: float
) -> Row:
    """One mission in a worker process; every failure is the row's error."""
    out = root / _folder(config, seed, policy)
    out.mkdir(parents=True, exist_ok=True)
    sim_opts = dict(
        opts, seed=seed, policy=policy, out=str(out), speedup=speedup, timeout_s=timeout, plot=False
    )
    for stale in ("bench-result.json", "bench-sampled.json", "report.json"):
        (out / stale).unlink(missing_ok=True)
    t0 = time.time()
    error = ""
    with open(out / "sim.log", "wb") as log:
        proc = subprocess.Popen(
            [sys.executable, __file__, "--worker", json.dumps(sim_opts), str(out)],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=dict(os.environ, OMP_NUM_THREADS="1"),
            start_new_session=True,
        )
    sampler = Sampler(proc.pid)
    from sitl_harness.sim import SimOptions, Simulation

    # the sim's wait for its companions, its own timeout, then its stop and report
    hard = t0 + Simulation(SimOptions(**sim_opts)).ready_timeout() + timeout + 180.0
    try:
        while proc.poll() is None and time.time() < hard:
            sampler.sample()
            time.sleep(1.0)
        if proc.poll() is None:
            error = f"worker still running {hard - t0:.0f} s after its start: stopped"
    finally:
        _stop(proc, sampler)
    sampled = {
        "wall_s": round(time.time() - t0, 1),
        "returncode": proc.returncode,
        "error": error,
        "peak_kb": sampler.peak_kb,
        "cpu_s": sampler.cpu,
        "harness_peak_kb": sampler.harness_peak_kb,
        "harness_cpu_s": sampler.harness_cpu,
        "load": [round(x, 2) for x in sampler.load],
    }
    (out / "bench-sampled.json").write_text(json.dumps(sampled, indent=1))
    return row_from_folder(config, seed, policy, opts["drones"], out)


def _stop(proc: subprocess.Popen, sampler: Sampler) -> None:
    """The worker, asked to stop (SIGINT: the sim stops its companions and reports), then
    killed after 30 s; companions left behind are killed too (each is its own session)."""
    sampler.drones.update(_children(proc.pid))  # those spawned since the last sample
    if proc.poll() is None:
        with contextlib.suppress(OSError):
            os.killpg(proc.pid, signal.SIGINT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(30.0)
    if proc.poll() is None:
        with contextlib.suppress(OSError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    sampler.kill_companions()


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def row_from_folder(config: str, seed: int, policy: str, drones: int, out: Path) -> Row:
    """The row of a run from what its folder holds (the worker's result, the sim's report,
    the companions' logs, the sampled memory and CPU): what --rescan recomputes."""
    row = Row(config, seed, policy, drones, out=str(out))
    sampled = _read_json(out / "bench-sampled.json") or {}
    res = _read_json(out / "bench-result.json")
    row.wall_s = sampled.get("wall_s", 0.0)
    row.error = sampled.get("error", "")
    if res is None:
        tail = (out / "sim.log").read_text(errors="replace").strip().splitlines()[-1:]
        row.error = row.error or (
            f"worker exit status {sampled.get('returncode')}: {' '.join(tail)[:300]}"
        )
        row.reason = "no report"
        report = _read_json(out / "report.json")
        if report is not None:
            summarise(row, report, None, out)
    else:
        row.error = row.error or res.get("error", "")
        # the start's own stamp where the sim has one: its t_start is taken once the broker
        # confirmed the start, after the quickest drones may have accepted it
        summarise(row, res["report"], res.get("t_sent") or res.get("t_start"), out)
    peaks = list(sampled.get("peak_kb", {}).values())
    if peaks:
        row.rss_mb_per_companion = round(statistics.mean(peaks) / 1024, 1)
        row.rss_mb_max = round(max(peaks) / 1024, 1)
    cpu = (res or {}).get("report", {}).get("cpu_s") or sampled.get("cpu_s")
    if cpu:
        row.cpu_s_per_companion = round(statistics.mean(cpu.values()), 2)
    if sampled.get("harness_cpu_s") is not None:
        row.harness_cpu_s = round(sampled["harness_cpu_s"], 1)
    row.harness_rss_mb = round(sampled.get("harness_peak_kb", 0) / 1024, 1) or None
    if sampled.get("load"):
        row.load_mean = round(statistics.mean(sampled["load"]), 1)
        row.load_max = round(max(sampled["load"]), 1)
    return row


def rescan(root: Path) -> list[Row]:
    """Rows of every run folder under `root` (``<config>-s<seed>-<policy>``)."""
    import re

    rows = []
    for out in sorted(root.iterdir()):
        m = re.fullmatch(r"(\w+)-s(\d+)-(.+)", out.name)
        if m and m.group(1) in MATRIX and out.is_dir():
            config, seed, policy = m.group(1), int(m.group(2)), m.group(3)
            rows.append(row_from_folder(config, seed, policy, MATRIX[config][0]["drones"], out))
    return rows


def worker(opts_json: str, out_dir: str) -> int:
    """In the worker process: fly the mission, write the report and the start time."""
    import asyncio
    import logging

    from sitl_harness.sim import SimOptions, Simulation

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    sim = Simulation(SimOptions(**json.loads(opts_json)))
    out: dict = {"t_start": None, "error": ""}
    try:
        rep = asyncio.run(sim.run())
        out["report"] = asdict(rep)
    except Exception as exc:  # noqa: BLE001 - the bench reports it as the run's error
        out["error"] = f"{type(exc).__name__}: {exc}"
        out["report"] = asdict(sim.report_) if sim.report_ is not None else {}
    out["t_start"] = sim.t_start
    sent = getattr(sim, "start_sent", None)  # the start's own stamp (HLC, wall-clock based)
    out["t_sent"] = sent.stamp_us / 1e6 if sent is not None else None
    (Path(out_dir) / "bench-result.json").write_text(json.dumps(out, default=list))
    return 0


# ---------------------------------------------------------------------------- output
def _f(x, fmt="{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def table(rows: list[Row]) -> str:
    head = (
        "| run | policy | ok | steps / ref | ratio | start spread s (entry / phase) | "
        "start received / accepted s | "
        "latency p50 / p99 ms | peer / operator kB | CPU s / companion | RSS MB / companion | "
        "harness CPU s / RSS MB | link lost / streams refused | nice | load mean / max | wall s |"
    )
    lines = [head, "|" + "---|" * 16]
    for r in rows:
        ref = r.optimum if r.ratio_to == "optimum" else r.tight_bound
        lines.append(
            f"| {r.config} s{r.seed} | {r.policy_used or r.policy} | "
            f"{'yes' if r.ok else 'NO: ' + (r.error or r.reason)[:60]} | "
            f"{_f(r.cover_steps, '{}')} / {_f(ref, '{}')}{'' if r.ratio_to == 'optimum' else ' (bound)'} | "
            f"{_f(r.ratio, '{:.3f}')} | {_f(r.cover_entry_spread_s)} / {_f(r.start_spread_s, '{:.1f}')} | "
            f"{_f(r.received_max_s)} / {_f(r.confirm_max_s)} ({r.confirmed}/{r.drones}) | "
            f"{_f(r.latency_p50_ms, '{:.0f}')} / {_f(r.latency_p99_ms, '{:.0f}')} | "
            f"{r.bus_peer_bytes / 1e3:.0f} / {r.bus_operator_bytes / 1e3:.0f} | "
            f"{_f(r.cpu_s_per_companion, '{:.1f}')} | {_f(r.rss_mb_per_companion, '{:.0f}')} | "
            f"{_f(r.harness_cpu_s, '{:.0f}')} / {_f(r.harness_rss_mb, '{:.0f}')} | "
            f"{r.link_lost} / {r.streams_refused} | {_f(r.companion_nice, '{}')} | "
            f"{_f(r.load_mean, '{:.1f}')} / {_f(r.load_max, '{:.1f}')} | {r.wall_s:.0f} |"
        )
    return "\n".join(lines)


def summary(rows: list[Row]) -> list[dict]:
    """Per (config, policy): mean / worst ratio over the runs that reached one, and more."""
    groups: dict[tuple[str, str], list[Row]] = {}
    for r in rows:
        groups.setdefault((r.config, r.policy), []).append(r)
    out = []
    for (config, policy), rs in groups.items():
        ratios = [r.ratio for r in rs if r.ratio is not None]
        p99 = [r.latency_p99_ms for r in rs if r.latency_p99_ms is not None]
        conf = [r.confirm_max_s for r in rs if r.confirm_max_s is not None]
        out.append(
            {
                "config": config,
                "policy": policy,
                "runs": len(rs),
                "ok": sum(r.ok for r in rs),
                "ratio_mean": round(statistics.mean(ratios), 3) if ratios else None,
                "ratio_worst": max(ratios) if ratios else None,
                "ratio_to": rs[0].ratio_to,
                "latency_p99_ms_worst": max(p99) if p99 else None,
                "confirm_max_s_worst": max(conf) if conf else None,
            }
        )
    return out


def parse_seeds(text: str) -> list[int]:
    """``0-4,7`` -> [0, 1, 2, 3, 4, 7]."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise SystemExit(f"bench_live: --seeds: {part!r} is not N or N-M")
        seeds += range(int(lo), int(hi) + 1) if sep else [int(lo)]
    return seeds


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt  # so that a run in flight is stopped (run_one's finally)


def main() -> int:
    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        return worker(sys.argv[2], sys.argv[3])
    signal.signal(signal.SIGTERM, _interrupt)
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--only", default=",".join(MATRIX), help=f"configs, comma-separated ({', '.join(MATRIX)})"
    )
    ap.add_argument(
        "--seeds", help="seeds for every chosen config, e.g. 0-4 (default: the issue's)"
    )
    ap.add_argument("--policies", default=",".join(POLICIES), help="default: auto,bottleneck")
    ap.add_argument("--speedup", type=float, default=4.0, help="the sim's (default 4)")
    ap.add_argument("--timeout", type=float, default=900.0, help="wall s per run (default 900)")
    ap.add_argument("--out", default="runs/bench-live", help="run folders go here")
    ap.add_argument("--json", help="write every row and the summary here")
    ap.add_argument(
        "--rescan",
        action="store_true",
        help="fly nothing: recompute the rows of every run folder already under --out",
    )
    a = ap.parse_args()
    configs = [c.strip() for c in a.only.split(",") if c.strip()]
    unknown = [c for c in configs if c not in MATRIX]
    if unknown:
        raise SystemExit(f"bench_live: unknown config {unknown[0]!r} (known: {', '.join(MATRIX)})")
    policies = [p.strip() for p in a.policies.split(",") if p.strip()]
    from models.errors import ModelError
    from models.registry import parse_policy

    for p in policies:
        if p != "auto":
            try:
                parse_policy(p)
            except ModelError as exc:
                raise SystemExit(f"bench_live: --policies: {exc}") from None
    seeds = parse_seeds(a.seeds) if a.seeds else None
    root = Path(a.out)
    rows: list[Row] = rescan(root) if a.rescan else []
    load0 = os.getloadavg()
    todo = [
        (config, seed, policy)
        for config in (configs if not a.rescan else ())
        for seed in (seeds if seeds is not None else MATRIX[config][1])
        for policy in policies
    ]
    try:
        for config, seed, policy in todo:
            opts = MATRIX[config][0]
            row = run_one(config, seed, policy, opts, root, a.timeout, a.speedup)
            rows.append(row)
            print(
                f"{config} seed {seed} {row.policy_used or policy}: "
                f"{'ok' if row.ok else 'FAILED'} ratio {_f(row.ratio, '{:.3f}')} "
                f"({row.ratio_to}) p99 {_f(row.latency_p99_ms, '{:.0f}')} ms, "
                f"RSS {_f(row.rss_mb_per_companion, '{:.0f}')} MB, {row.wall_s:.0f} s"
                + (f" [{row.error or row.reason}]" if not row.ok else ""),
                file=sys.stderr,
                flush=True,
            )
    except KeyboardInterrupt:  # the run in flight was stopped; the finished ones are reported
        print(f"bench_live: interrupted after {len(rows)} of {len(todo)} runs", file=sys.stderr)
    print(table(rows))
    summ = summary(rows)
    print()
    for s in summ:
        print(
            f"{s['config']:8s} {s['policy']:10s} runs {s['runs']} ok {s['ok']}  "
            f"ratio mean {_f(s['ratio_mean'], '{:.3f}')} worst {_f(s['ratio_worst'], '{:.3f}')} "
            f"(to the {s['ratio_to']}), latency p99 worst {_f(s['latency_p99_ms_worst'], '{:.0f}')} ms, "
            f"start confirmed within {_f(s['confirm_max_s_worst'])} s"
        )
    if a.json:
        Path(a.json).write_text(
            json.dumps(
                {
                    "machine": {
                        "python": platform.python_version(),
                        "cpus": os.cpu_count(),
                        "load_before": load0,
                        "load_after": os.getloadavg(),
                        "nice": os.nice(0),
                    },
                    "rows": [asdict(r) for r in rows],
                    "summary": summ,
                },
                indent=2,
            )
            + "\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
