"""The operator's web view server: the page, live updates, start and abort (docs/operator.md).

A small asyncio HTTP/1.1 server (one request per connection) with these routes:

==========================  ============================================================
GET  /                      the page (static/index.html); GET /static/<file> its assets
GET  /api/config            mode (live or replay), whether control is enabled, tile URL
GET  /api/stream            server-sent events: ``init`` (everything), then a ``frame``
                            every 1/rate s (drones, progress; points, log when changed)
GET  /api/replay            replay mode: the run's whole timeline (replay.load_run)
POST /api/check             {"mission": TOML}: validated as the drones will; a summary
POST /api/start             {"mission": TOML, "drone": ""}: only with control enabled
POST /api/abort             {"action": "rtl"|"land"|"hold", "drone": ""}: control only
==========================  ============================================================

Rules: read-only unless ``control``; the bus credentials and keys stay here (the page
only ever talks to this server); bound to 127.0.0.1 unless told otherwise, and then only
with a token (``check_binding``), which every API request must carry (``?token=`` or
``Authorization: Bearer``; the page passes on the one in its own URL). Without a token the Host header must name a loopback
address (no DNS rebinding); a POST must be JSON and, when it has an Origin, come from
this server's own origin (no cross-site requests). Bad requests are counted and dropped.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import json
import logging
import threading
from dataclasses import dataclass, field
from importlib import resources
from urllib.parse import parse_qs, urlsplit

from swarm_companion.errors import UsageError
from swarm_companion.web.model import LiveView, progress_of

log = logging.getLogger("swarm_companion.web")

MAX_HEADER_BYTES = 16 * 1024
MAX_BODY_BYTES = 256 * 1024  # a mission document is at most 64 KiB, JSON-escaped
MAX_STREAMS = 32
STREAM_QUEUE = 8  # frames a slow page may fall behind before it is dropped
MIN_TOKEN = 12
TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".txt": "text/plain; charset=utf-8",
}
READ_ONLY = "read-only view: start the server with --control to allow start and abort"


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_binding(host: str, token: str) -> None:
    """UsageError unless the server may listen on `host` with this token: 127.0.0.1 (any
    loopback address) without one, any other address only with a token."""
    if token and len(token) < MIN_TOKEN:
        raise UsageError(f"the web token must be at least {MIN_TOKEN} characters")
    if not is_loopback(host) and not token:
        raise UsageError(
            f"serving the operator view on {host} (beyond this machine) needs a token: "
            "--token or SWARM_OPERATOR_TOKEN"
        )


def parse_listen(text: str, default_port: int = 8765) -> tuple[str, int]:
    """'HOST:PORT', 'HOST' or ':PORT' -> (host, port); UsageError otherwise."""
    host, sep, port = text.rpartition(":") if ":" in text else (text, "", "")
    host = host.strip("[]") or "127.0.0.1"
    if sep and not port.isdigit() or (port and not 0 <= int(port) <= 65535):
        raise UsageError(f"listen address must be HOST:PORT, got {text!r}")
    return host, int(port) if port else default_port


class HttpError(Exception):
    def __init__(self, status: int, message: str, counter: str = "") -> None:
        super().__init__(message)
        self.status, self.counter = status, counter


@dataclass
class Request:
    method: str
    path: str
    query: dict[str, str]
    headers: dict[str, str]
    body: bytes = b""

    def json(self) -> dict:
        if not self.headers.get("content-type", "").startswith("application/json"):
            raise HttpError(415, "requests must be JSON (Content-Type: application/json)", "bad")
        try:
            doc = json.loads(self.body.decode())
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise HttpError(400, "the request body is not valid JSON", "bad") from None
        if not isinstance(doc, dict):
            raise HttpError(400, "the request body must be a JSON object", "bad")
        return doc


async def read_request(reader: asyncio.StreamReader) -> Request:
    try:
        head = await reader.readuntil(b"\r\n\r\n")
    except asyncio.LimitOverrunError:
        raise HttpError(431, "request header too large", "bad") from None
    except asyncio.IncompleteReadError:
        raise HttpError(400, "incomplete request", "bad") from None
    if len(head) > MAX_HEADER_BYTES:
        raise HttpError(431, "request header too large", "bad")
    try:
        lines = head.decode("latin-1").split("\r\n")
        method, target, _version = lines[0].split(" ")
        headers = {}
        for line in lines[1:]:
            if line:
                k, _, v = line.partition(":")
                headers[k.strip().lower()] = v.strip()
        size = int(headers.get("content-length", "0"))
    except ValueError:
        raise HttpError(400, "malformed request", "bad") from None
    if size < 0 or size > MAX_BODY_BYTES:
        raise HttpError(413, f"request body over {MAX_BODY_BYTES} bytes", "bad")
    body = await reader.readexactly(size) if size else b""
    url = urlsplit(target)
    query = {k: v[-1] for k, v in parse_qs(url.query).items()}
    return Request(method, url.path, query, headers, body)


def _static_files() -> dict[str, tuple[bytes, str]]:
    base = resources.files("swarm_companion.web") / "static"
    out = {}
    for entry in base.iterdir():
        suffix = "." + entry.name.rpartition(".")[2]
        if entry.is_file() and suffix in TYPES:
            out[entry.name] = (entry.read_bytes(), TYPES[suffix])
    return out


@dataclass(eq=False)
class _Stream:
    queue: asyncio.Queue = field(default_factory=lambda: asyncio.Queue(STREAM_QUEUE))
    dropped: bool = False


class WebServer:
    """Serves the page for a LiveView fed by a WebOperator (``attach``) or a replay."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8765,
        *,
        token: str = "",
        control: bool = False,
        tiles: str = "",
        replay: dict | None = None,
        rate_hz: float = 4.0,
    ) -> None:
        check_binding(host, token)
        self.host, self.port, self.token = host, port, token
        self.control, self.tiles, self.replay = control, tiles, replay
        self.period = 1.0 / rate_hz
        self.view = LiveView()
        self.op = None
        self.cfg = None
        self.counters: dict[str, int] = dict.fromkeys(
            ("requests", "bad", "unauthorized", "read_only", "streams_dropped", "commands"), 0
        )
        self._files = _static_files()
        self._server: asyncio.base_events.Server | None = None
        self._streams: set[_Stream] = set()
        self._tasks: set[asyncio.Task] = set()
        self._since: dict = {}
        self._progress: asyncio.Task | None = None

    # ---- lifecycle ----------------------------------------------------------------------
    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    async def start(self) -> WebServer:
        try:
            self._server = await asyncio.start_server(
                self._handle, self.host, self.port, limit=MAX_HEADER_BYTES
            )
        except OSError as exc:
            raise UsageError(
                f"cannot listen on {self.host}:{self.port}: {exc.strerror or exc}"
            ) from None
        self.port = self._server.sockets[0].getsockname()[1]
        self._spawn(self._ticker(), "web-ticker")
        log.info(
            "operator web view serving",
            extra={"url": self.url.split("?")[0], "control": self.control},
        )
        return self

    def _spawn(self, coro, name: str) -> asyncio.Task:
        task = asyncio.create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._done)
        return task

    def _done(self, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            exc = task.exception()
            log.error(
                "web view task failed",
                extra={"task": task.get_name(), "error": f"{type(exc).__name__}: {exc}"},
            )
            self.view.note(f"server task {task.get_name()} failed: {exc}", "error")

    async def attach(self, cfg, mission=None) -> None:
        """Listen to the swarm on bus `cfg` (and draw `mission`, a geo Mission, if known)."""
        from swarm_companion.web.bus import WebOperator

        self.cfg = cfg
        if mission is not None:
            self.view.set_mission(mission)
        self.op = WebOperator(cfg, self.view)
        self.op.ensure_started()
        self._spawn(self._statuses(self.op), "web-status")

    async def _statuses(self, op) -> None:
        async for rep in op.status():
            self.view.on_status(rep.drone, rep.stamp, rep.status)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for s in list(self._streams):
            s.dropped = True
            with contextlib.suppress(asyncio.QueueFull):
                s.queue.put_nowait(None)
        if self.op is not None:
            with contextlib.suppress(Exception):
                await self.op.close()
        for t in list(self._tasks):
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)

    # ---- the update loop ------------------------------------------------------------------
    async def _ticker(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(self.period)
            if self.op is not None:
                connected = self.op.connected.is_set()
                if connected != self.view.bus["connected"]:
                    self.view.note(
                        "bus connected" if connected else "bus disconnected",
                        "info" if connected else "error",
                    )
                c = self.op.counters
                self.view.bus = {
                    "attached": True,
                    "connected": connected,
                    "accepted": c.accepted,
                    "rejected": c.dropped,
                }
            self._refresh_progress(loop)
            if not self._streams:
                continue
            data = _event("frame", self.view.frame(self._since))
            for s in list(self._streams):
                try:
                    s.queue.put_nowait(data)
                except asyncio.QueueFull:  # a page that cannot keep up: dropped, it reconnects
                    s.dropped = True
                    self._streams.discard(s)
                    self.counters["streams_dropped"] += 1

    def _refresh_progress(self, loop) -> None:
        key = self.view.progress_instance()
        if key == self.view._progress_key or (self._progress and not self._progress.done()):
            return
        self.view._progress_key = key
        if key is None:
            self.view.progress = {}
            return

        async def compute() -> None:
            self.view.progress = await loop.run_in_executor(None, progress_of, *key)

        self._progress = self._spawn(compute(), "web-progress")

    # ---- HTTP ---------------------------------------------------------------------------
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.counters["requests"] += 1
        try:
            try:
                req = await asyncio.wait_for(read_request(reader), 10.0)
                self._authorize(req)
                if req.method == "GET" and req.path == "/api/stream":
                    await self._stream(writer)
                    return
                status, ctype, body = await self._route(req)
            except HttpError as exc:
                if exc.counter:
                    self.counters[exc.counter] += 1
                status, ctype = exc.status, "application/json"
                body = json.dumps({"error": str(exc)}).encode()
            except (TimeoutError, asyncio.IncompleteReadError):
                self.counters["bad"] += 1
                return
            except (ConnectionError, OSError):
                raise
            except Exception as exc:  # a bug: this request fails, the server goes on
                log.exception("web request failed")
                status, ctype = 500, "application/json"
                body = json.dumps({"error": f"internal error: {type(exc).__name__}"}).encode()
            _respond(writer, status, ctype, body)
            await writer.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    def _authorize(self, req: Request) -> None:
        # the page and its assets hold no data: only the API needs the token
        if self.token and req.path.startswith("/api/"):
            supplied = req.query.get("token", "")
            auth = req.headers.get("authorization", "")
            if auth.lower().startswith("bearer "):
                supplied = auth[7:].strip()
            if not hmac.compare_digest(supplied.encode(), self.token.encode()):
                raise HttpError(401, "a valid token is required", "unauthorized")
        elif not self.token:
            host = urlsplit("//" + req.headers.get("host", "")).hostname or ""
            if not is_loopback(host):
                raise HttpError(403, "this server answers only to a loopback Host", "unauthorized")
        if req.method == "POST":
            origin = req.headers.get("origin")
            if origin is not None and origin != "http://" + req.headers.get("host", ""):
                raise HttpError(403, "cross-origin request refused", "unauthorized")

    async def _route(self, req: Request) -> tuple[int, str, bytes]:
        m, p = req.method, req.path
        if m == "GET" and p in ("/", "/index.html"):
            return (200, *self._file("index.html"))
        if m == "GET" and p.startswith("/static/"):
            return (200, *self._file(p.removeprefix("/static/")))
        if m == "GET" and p == "/api/config":
            return _json(
                {
                    "mode": "replay" if self.replay is not None else "live",
                    "control": self.control and self.replay is None,
                    "tiles": self.tiles,
                    "rate_hz": round(1.0 / self.period, 2),
                    "aborts": ["rtl", "land", "hold"],
                    "prefix": self.cfg.prefix if self.cfg is not None else "",
                }
            )
        if m == "GET" and p == "/api/replay":
            if self.replay is None:
                raise HttpError(404, "not a replay", "bad")
            return _json(self.replay)
        if m == "GET" and p == "/api/counters":
            return _json(dict(self.counters, streams=len(self._streams)))
        if m == "POST" and p == "/api/check":
            mission = self._mission(req.json())
            return _json({"ok": True, "summary": _summary(mission)})
        if m == "POST" and p in ("/api/start", "/api/abort"):
            return _json(await self._command(p.removeprefix("/api/"), req.json()))
        raise HttpError(404, f"no such resource: {m} {p}", "bad")

    def _file(self, name: str) -> tuple[str, bytes]:
        if name not in self._files:
            raise HttpError(404, f"no such file: {name}", "bad")
        body, ctype = self._files[name]
        return ctype, body

    def _mission(self, doc: dict):
        """The mission of a request, validated as `mission start` and the drones do."""
        from companion.errors import ConfigError
        from geo.errors import GeoError
        from geo.mission import loads_mission

        text, name = doc.get("mission"), doc.get("name") or "mission file"
        if not isinstance(text, str) or not text.strip():
            raise HttpError(400, "choose a mission file (TOML)")
        if not isinstance(name, str):
            raise HttpError(400, "the file name must be a string")
        from geo.limits import DEFAULT_SUMMARY_K

        k = self.cfg.summary_k if self.cfg is not None else DEFAULT_SUMMARY_K
        try:
            # files=False: a file chosen in a browser has no folder here; area.file must be inlined
            return loads_mission(text, source=name[:80], files=False, summary_k=k)
        except (GeoError, ConfigError) as exc:
            raise HttpError(400, str(exc).splitlines()[0]) from None

    async def _command(self, action: str, doc: dict) -> dict:
        from companion.bus.codec import ABORT_ACTIONS, valid_id
        from companion.errors import ConfigError, MissionError

        if not self.control or self.replay is not None:
            raise HttpError(403, READ_ONLY, "read_only")
        if self.op is None:
            raise HttpError(503, "not connected to a swarm")
        drone = doc.get("drone", "") or ""
        if not isinstance(drone, str) or (drone and not valid_id(drone)):
            raise HttpError(400, "drone must be a drone id or empty (every drone)")
        who = drone or "all drones"
        try:
            if action == "start":
                mission = self._mission(doc)
                if drone:
                    mission.drone(drone)
                from companion.mission import START_IN_S

                # the CLI's default: the swarm enters coverage together
                await self.op.start(mission.to_toml(), drones=drone, start_in=START_IN_S)
                self.view.set_mission(mission)
                text = f"start of mission {mission.id} sent to {who}"
            else:
                act = doc.get("action", "rtl")
                if act not in ABORT_ACTIONS:
                    raise HttpError(400, f"abort action must be one of {', '.join(ABORT_ACTIONS)}")
                await self.op.abort(str(act), drones=drone)
                text = f"abort ({act}) sent to {who}"
        except (ConfigError, ValueError) as exc:  # GeoError is a ValueError
            raise HttpError(400, str(exc).splitlines()[0]) from None
        except MissionError as exc:
            raise HttpError(502, str(exc)) from None
        self.counters["commands"] += 1
        self.view.note(text, "command")
        log.info("operator command from the web view", extra={"action": action, "target": who})
        return {"ok": True, "message": text}

    async def _stream(self, writer: asyncio.StreamWriter) -> None:
        if len(self._streams) >= MAX_STREAMS:
            raise HttpError(503, "too many open pages")
        writer.write(
            b"HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\nCache-Control: no-store\r\n"
            b"Connection: close\r\n\r\nretry: 1000\n\n"
        )
        writer.write(_event("init", self.view.init()))
        await writer.drain()
        s = _Stream()
        self._streams.add(s)
        try:
            while not s.dropped or not s.queue.empty():
                data = await s.queue.get()
                if data is None:
                    return
                writer.write(data)
                await asyncio.wait_for(writer.drain(), 5.0)
        except TimeoutError:
            self.counters["streams_dropped"] += 1
        finally:
            self._streams.discard(s)


def _summary(mission) -> dict:
    g = mission.grid()
    return {
        "id": mission.id,
        "drones": list(mission.drone_ids),
        "grid": [g.rows, g.cols],
        "cell_size": g.cell_size,
        "known_points": len(mission.interest_points),
    }


def _event(name: str, data: dict) -> bytes:
    return f"event: {name}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode()


def _json(doc: dict) -> tuple[int, str, bytes]:
    return 200, "application/json", json.dumps(doc, separators=(",", ":")).encode()


REASONS = {200: "OK", 400: "Bad Request", 401: "Unauthorized", 403: "Forbidden", 404: "Not Found"}


def _respond(writer: asyncio.StreamWriter, status: int, ctype: str, body: bytes) -> None:
    head = (
        f"HTTP/1.1 {status} {REASONS.get(status, 'Error')}\r\nContent-Type: {ctype}\r\n"
        f"Content-Length: {len(body)}\r\nCache-Control: no-store\r\n"
        "X-Content-Type-Options: nosniff\r\nX-Frame-Options: DENY\r\n"
        "Content-Security-Policy: default-src 'self'; img-src 'self' data: *\r\n"
        "Connection: close\r\n\r\n"
    )
    writer.write(head.encode() + body)


class WebThread:
    """A WebServer on its own event loop in a daemon thread (for the sim: its loop is busy
    flying). ``start`` raises the server's start errors here; ``attach`` is thread-safe."""

    def __init__(self, server: WebServer) -> None:
        self.server = server
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="web", daemon=True)

    def _call(self, coro, timeout: float = 10.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def start(self) -> WebThread:
        self._thread.start()
        try:
            self._call(self.server.start())
        except BaseException:
            self.stop()
            raise
        return self

    def attach(self, cfg, mission=None) -> None:
        self._call(self.server.attach(cfg, mission))

    def stop(self) -> None:
        if self._thread.is_alive():
            with contextlib.suppress(Exception):
                self._call(self.server.close(), 15.0)
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(5.0)
        if not self._thread.is_alive():
            self.loop.close()
