"""MJPEG over HTTP: serve a (simulated) camera the way IP cameras do.

``MjpegServer(get_frame).start()`` listens on 127.0.0.1 (port 0: an ephemeral port) and
answers ``GET /`` (any path but ``/snapshot.jpg``) with a ``multipart/x-mixed-replace``
stream of JPEG parts, one per frame ``get_frame()`` returns, at most ``fps`` a second and
only when the frame changed. ``GET /snapshot.jpg`` returns the latest frame once. The
stream is what ``cv2.VideoCapture(server.url)`` (OpenCV's FFmpeg backend), browsers and
``ffplay`` read.

``get_frame`` returns a BGR uint8 image, ready JPEG bytes, or None while no frame is
available; it is called from the server's threads. Several clients may stream at once;
each has its own thread, so a slow client never blocks another. ``stop()`` ends all
streams and closes the socket.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np

log = logging.getLogger(__name__)

BOUNDARY = "frame"


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.0"

    def log_message(self, format: str, *args) -> None:  # noqa: A002 - http.server's name
        log.debug("mjpeg http", extra={"client": self.client_address[0], "request": format % args})

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        owner = self.server.owner
        if self.path.split("?")[0] == "/snapshot.jpg":
            jpeg = owner.wait_jpeg(timeout=owner.snapshot_timeout)
            if jpeg is None:
                self.send_error(503, "no frame yet")
                return
            self.send_response(200)
            self.send_header("Content-Type", "image/jpeg")
            self.send_header("Content-Length", str(len(jpeg)))
            self.send_header("Cache-Control", "no-cache")
            self.end_headers()
            self.wfile.write(jpeg)
            return
        self.send_response(200)
        self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
        self.send_header("Cache-Control", "no-cache, no-store")
        self.send_header("Pragma", "no-cache")
        self.send_header("Connection", "close")
        self.end_headers()
        owner.clients += 1
        log.info(
            "mjpeg client connected", extra={"client": self.client_address[0], "port": owner.port}
        )
        last = None
        try:
            while not owner.stopping.is_set():
                t0 = time.monotonic()
                jpeg = owner.wait_jpeg(timeout=0.5)
                if jpeg is not None and jpeg is not last:
                    self.wfile.write(
                        f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n\r\n".encode()
                    )
                    self.wfile.write(jpeg)
                    self.wfile.write(b"\r\n")
                    self.wfile.flush()
                    last = jpeg
                    owner.frames_sent += 1
                owner.stopping.wait(max(0.0, owner.period - (time.monotonic() - t0)))
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            pass
        finally:
            owner.clients -= 1
            log.info(
                "mjpeg client gone", extra={"client": self.client_address[0], "port": owner.port}
            )


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    owner: MjpegServer


class MjpegServer:
    """Serve ``get_frame()`` as an MJPEG stream over HTTP (see the module docstring).

    Args:
        get_frame: returns the current frame (BGR ndarray or JPEG bytes) or None.
        port: TCP port on ``host``; 0 picks a free ephemeral port (see ``port`` after start).
        host: address to bind; loopback by default.
        fps: the most frames a second sent to each client.
        quality: JPEG quality used for ndarray frames.
        snapshot_timeout: how long ``/snapshot.jpg`` waits for a first frame (then 503).

    A frame counts as new when ``get_frame`` returns a different object than last time.
    """

    def __init__(
        self,
        get_frame: Callable[[], np.ndarray | bytes | None],
        port: int = 0,
        host: str = "127.0.0.1",
        fps: float = 15.0,
        quality: int = 80,
        snapshot_timeout: float = 5.0,
    ):
        self.get_frame = get_frame
        self.host, self.port = host, port
        self.period = 1.0 / fps if fps > 0 else 0.0
        self.quality = quality
        self.snapshot_timeout = snapshot_timeout
        self.stopping = threading.Event()
        self.clients = 0
        self.frames_sent = 0
        self.errors = 0
        self._httpd: _Server | None = None
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._cache: tuple[int, object, bytes] | None = None  # (id, source, jpeg)

    @property
    def url(self) -> str:
        """The stream's URL, e.g. http://127.0.0.1:40123/stream.mjpg."""
        return f"http://{self.host}:{self.port}/stream.mjpg"

    @property
    def snapshot_url(self) -> str:
        return f"http://{self.host}:{self.port}/snapshot.jpg"

    def start(self) -> MjpegServer:
        """Bind and serve in a background thread; returns self."""
        if self._httpd is not None:
            return self
        self.stopping.clear()
        self._httpd = _Server((self.host, self.port), _Handler)
        self._httpd.owner = self
        self.port = self._httpd.server_address[1]
        self._thread = threading.Thread(
            target=self._httpd.serve_forever,
            kwargs={"poll_interval": 0.2},
            name=f"mjpeg-{self.port}",
            daemon=True,
        )
        self._thread.start()
        log.info("mjpeg serving", extra={"url": self.url})
        return self

    def stop(self) -> None:
        """End every stream and close the socket."""
        if self._httpd is None:
            return
        self.stopping.set()
        self._httpd.shutdown()
        self._httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._httpd = self._thread = None

    def __enter__(self) -> MjpegServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def current_jpeg(self) -> bytes | None:
        """The current frame as JPEG bytes (encoded once per new frame), or None."""
        try:
            frame = self.get_frame()
        except Exception:  # a broken source must not kill the server
            self.errors += 1
            log.exception("mjpeg get_frame failed", extra={"port": self.port})
            return None
        if frame is None:
            return None
        with self._lock:
            if self._cache is not None and self._cache[1] is frame:
                return self._cache[2]
            if isinstance(frame, bytes | bytearray):
                jpeg = bytes(frame)
            else:
                ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
                if not ok:
                    self.errors += 1
                    return None
                jpeg = buf.tobytes()
            self._cache = (id(frame), frame, jpeg)
            return jpeg

    def wait_jpeg(self, timeout: float) -> bytes | None:
        """Poll ``current_jpeg`` until a frame is there or ``timeout`` seconds pass."""
        deadline = time.monotonic() + timeout
        while True:
            jpeg = self.current_jpeg()
            if jpeg is not None or time.monotonic() >= deadline or self.stopping.is_set():
                return jpeg
            self.stopping.wait(0.02)


class CameraFeed:
    """Renders a SimCamera in a background thread at ``fps``, for an MjpegServer.

    ``pose_at()`` returns the camera's current ``geo.Pose`` (or a ``(pose, velocity_ned,
    yaw_rate)`` tuple for motion blur), or None while the vehicle has no position. Dropped
    frames leave the previous frame in place (the stream simply skips one).
    ``latest()`` is the ``get_frame`` of the server::

        feed = CameraFeed(sim, pose_at, fps=10).start()
        server = MjpegServer(feed.latest).start()
    """

    def __init__(self, sim, pose_at: Callable[[], object], fps: float = 10.0):
        self.sim, self.pose_at, self.period = sim, pose_at, 1.0 / fps
        self._latest: np.ndarray | bytes | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.rendered = 0
        self.errors = 0

    def latest(self) -> np.ndarray | bytes | None:
        """The latest frame, as JPEG bytes when the camera compresses, else BGR."""
        return self._latest

    def step(self) -> None:
        """Render one frame now (the thread calls this every period)."""
        got = self.pose_at()
        if got is None:
            return
        pose, velocity, yaw_rate = got if isinstance(got, tuple) else (got, (0.0, 0.0, 0.0), 0.0)
        frame = self.sim.render(pose, velocity=velocity, yaw_rate=yaw_rate)
        if frame.image is not None:
            self._latest = frame.jpeg if frame.jpeg is not None else frame.image
            self.rendered += 1

    def _run(self) -> None:
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                self.step()
            except Exception:  # keep serving: a bad pose must not end the feed
                self.errors += 1
                log.exception("camera feed render failed")
            self._stop.wait(max(0.0, self.period - (time.monotonic() - t0)))

    def start(self) -> CameraFeed:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="camera-feed", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
