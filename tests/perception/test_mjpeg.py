"""MJPEG server: read by OpenCV's FFmpeg backend, snapshots, several clients, failures."""

import http.client
import threading
import time
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest

from geo import Camera
from sitl_harness.camera import SimCamera
from sitl_harness.mjpeg import CameraFeed, MjpegServer
from sitl_harness.scene import generate_scene

pytestmark = pytest.mark.timeout(60)


def numbered(k: int) -> np.ndarray:
    """A frame that carries its number k in the brightness of its left half."""
    img = np.full((96, 128, 3), 30, np.uint8)
    img[:, :64] = (k * 17) % 200 + 40
    return img


class Source:
    """Changes frame every ``every`` calls; counts calls."""

    def __init__(self, every: int = 1):
        self.calls, self.every, self._frame, self._k = 0, every, None, -1

    def __call__(self):
        self.calls += 1
        k = self.calls // self.every
        if k != self._k:
            self._k, self._frame = k, numbered(k)
        return self._frame


def number_of(img: np.ndarray) -> int:
    level = float(img[:, :64].mean())
    return int(round((level - 40) / 17))


def test_opencv_videocapture_reads_the_stream():
    with MjpegServer(Source(), fps=30) as srv:
        assert srv.port > 0 and srv.url.startswith(f"http://127.0.0.1:{srv.port}/")
        cap = cv2.VideoCapture(srv.url, cv2.CAP_FFMPEG)
        try:
            assert cap.isOpened()
            got = []
            for _ in range(8):
                ok, img = cap.read()
                assert ok and img.shape == (96, 128, 3)
                assert abs(float(img[:, 64:].mean()) - 30) < 3  # the frame, through JPEG
                got.append(number_of(img))
        finally:
            cap.release()
        assert got == sorted(got) and len(set(got)) >= 4  # new frames, in order
        assert srv.frames_sent >= 8


def test_unchanged_frames_are_not_resent():
    frame = numbered(3)
    with MjpegServer(lambda: frame, fps=50) as srv:
        conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=5)
        conn.request("GET", "/stream.mjpg")
        resp = conn.getresponse()
        assert resp.status == 200
        assert resp.getheader("Content-Type") == "multipart/x-mixed-replace; boundary=frame"
        head = resp.read(200)
        assert head.startswith(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: ")
        time.sleep(0.3)
        conn.close()
        assert srv.frames_sent == 1


def test_snapshot_and_no_frame_yet():
    with MjpegServer(Source()) as srv:
        data = urllib.request.urlopen(srv.snapshot_url, timeout=5).read()
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (96, 128, 3)
    with MjpegServer(lambda: None, snapshot_timeout=0.2) as srv:
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(srv.snapshot_url, timeout=5)
        assert err.value.code == 503


def test_jpeg_bytes_are_served_as_they_are():
    ok, buf = cv2.imencode(".jpg", numbered(5))
    with MjpegServer(lambda: buf.tobytes()) as srv:
        assert urllib.request.urlopen(srv.snapshot_url, timeout=5).read() == buf.tobytes()


def test_a_failing_source_is_counted_not_fatal():
    state = {"n": 0}

    def flaky():
        state["n"] += 1
        if state["n"] % 2:
            raise RuntimeError("camera glitch")
        return numbered(state["n"])

    with MjpegServer(flaky, fps=30) as srv:
        cap = cv2.VideoCapture(srv.url, cv2.CAP_FFMPEG)
        try:
            assert all(cap.read()[0] for _ in range(3))
        finally:
            cap.release()
        assert srv.errors >= 3


def test_two_clients_and_stop_ends_the_streams():
    srv = MjpegServer(Source(), fps=30).start()
    results = []

    def client():
        cap = cv2.VideoCapture(srv.url, cv2.CAP_FFMPEG)
        results.append(all(cap.read()[0] for _ in range(4)))
        cap.release()

    threads = [threading.Thread(target=client) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(20)
    assert results == [True, True]
    conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=5)
    conn.request("GET", "/")
    resp = conn.getresponse()
    resp.read(100)
    srv.stop()
    rest = resp.read()  # the server ends the stream: EOF, not a hang
    assert isinstance(rest, bytes)
    conn.close()
    with pytest.raises(OSError):
        urllib.request.urlopen(srv.snapshot_url, timeout=2)


def test_camera_feed_serves_the_simulated_camera():
    scene = generate_scene(41, size_m=(60.0, 60.0))
    sim = SimCamera(scene, Camera.from_fov(160, 120, 70.0), drop_prob=0.0)
    lat, lon = scene.centre
    from geo import Pose

    feed = CameraFeed(sim, lambda: Pose(lat, lon, 30.0), fps=20).start()
    try:
        with MjpegServer(feed.latest, fps=20) as srv:
            cap = cv2.VideoCapture(srv.url, cv2.CAP_FFMPEG)
            try:
                ok, img = cap.read()
            finally:
                cap.release()
    finally:
        feed.stop()
    assert ok and img.shape == (120, 160, 3)
    ref = (
        SimCamera(
            scene,
            sim.camera,
            blur=False,
            noise=False,
            exposure=False,
            jpeg_quality=None,
            drop_prob=0.0,
        )
        .render(Pose(lat, lon, 30.0))
        .image
    )
    # same view, up to noise, exposure drift and JPEG
    assert np.corrcoef(img.reshape(-1).astype(float), ref.reshape(-1).astype(float))[0, 1] > 0.8
    assert feed.rendered >= 1 and feed.errors == 0


def test_garbage_from_the_network_does_not_stop_the_server():
    import socket

    with MjpegServer(Source(), fps=30) as srv:
        for junk in (
            b"\x00\xff" * 300 + b"\r\n\r\n",
            b"GET\r\n\r\n",
            b"POST /x HTTP/1.1\r\n\r\n",
            b"GET /" + b"a" * 70000 + b" HTTP/1.1\r\n\r\n",
        ):
            with socket.create_connection(("127.0.0.1", srv.port), timeout=5) as s:
                s.sendall(junk)
                try:
                    s.recv(1024)
                except OSError:
                    pass
        data = urllib.request.urlopen(srv.snapshot_url, timeout=5).read()
        assert data[:2] == b"\xff\xd8"
