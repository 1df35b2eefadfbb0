"""`handvis serve` under abuse (issue 13, points 1-5): bounded memory, threads and answers.

Every test talks to a real server on 127.0.0.1 through raw sockets or http.client, as an
attacker would; the network is the tiny fixed test net from test_web.py.
"""
from __future__ import annotations

import http.client
import json
import socket
import struct
import threading
import time
import zlib

import cv2
import numpy as np
import pytest

from handvis.web.server import DemoApp, make_server, public_message
from handvis.detectors import WholeImageDetector
from handvis.io.imagesize import image_size, max_pixels_from
from handvis.inference.pipeline import HandVisibilityPipeline
from tests.test_web import fixed_net, png_bytes

MAX_PIXELS = 1_000_000


def bomb_png(width: int, height: int) -> bytes:
    """A valid 1-bit grey PNG of width x height zeros: a few KB that decode to width*height*3 bytes."""
    row = b"\x00" + b"\x00" * ((width + 7) // 8)
    idat = zlib.compress(row * height, 9)

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


class Server:
    def __init__(self, **kw):
        opts = {"max_connections": kw.pop("max_connections", 32)}
        pipe = HandVisibilityPipeline(fixed_net(), WholeImageDetector())
        self.app = DemoApp(pipe, detector_label="whole image (test)", model_label="test net",
                           max_upload_bytes=200_000, max_video_frames=3, max_pixels=MAX_PIXELS, **kw)
        self.srv = make_server(self.app, "127.0.0.1", 0, **opts)
        self.port = self.srv.server_address[1]
        self.thread = threading.Thread(target=self.srv.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.srv.shutdown()
        self.srv.server_close()

    def raw(self, request: bytes, *, wait: float = 10.0) -> bytes:
        """Send raw bytes, read until the server closes or ``wait`` seconds pass."""
        with socket.create_connection(("127.0.0.1", self.port), timeout=wait) as s:
            s.sendall(request)
            chunks = []
            try:
                while True:
                    part = s.recv(65536)
                    if not part:
                        break
                    chunks.append(part)
                    if b"\r\n\r\n" in b"".join(chunks) and _complete(b"".join(chunks)):
                        break
            except socket.timeout:
                pass
            return b"".join(chunks)

    def post(self, data: bytes, name: str, query: str = "") -> tuple[int, dict]:
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=30)
        try:
            conn.request("POST", f"/api/predict?name={name}{query}", body=data)
            r = conn.getresponse()
            return r.status, json.loads(r.read())
        finally:
            conn.close()


def _complete(resp: bytes) -> bool:
    head, _, body = resp.partition(b"\r\n\r\n")
    for line in head.split(b"\r\n"):
        if line.lower().startswith(b"content-length:"):
            return len(body) >= int(line.split(b":")[1])
    return False


def status_of(resp: bytes) -> int:
    assert resp.startswith(b"HTTP/"), resp[:200]
    return int(resp.split(b" ", 2)[1])


def body_of(resp: bytes) -> dict:
    return json.loads(resp.partition(b"\r\n\r\n")[2])


@pytest.fixture
def server():
    s = Server(timeout=2.0)
    yield s
    s.close()


# ----------------------------------------------------------------------------- 1. Content-Length

@pytest.mark.parametrize("headers, code, words", [
    (b"Content-Length: -1\r\n", 400, "Content-Length"),
    (b"", 411, "Content-Length"),
    (b"Transfer-Encoding: chunked\r\n", 411, "chunked"),
    (b"Content-Length: 1e3\r\n", 400, "Content-Length"),
])
def test_missing_negative_or_chunked_length_is_refused_before_reading(server, headers, code, words):
    # The client keeps its socket open and sends more: the old server read "until EOF" and never answered.
    request = b"POST /api/predict?name=a.png HTTP/1.1\r\nHost: x\r\n" + headers + b"\r\n" + b"x" * 1000
    t0 = time.monotonic()
    resp = server.raw(request, wait=8.0)
    assert resp, "no answer"
    assert status_of(resp) == code and words in body_of(resp)["error"]
    assert time.monotonic() - t0 < 6.0  # answered, not left waiting for EOF


def test_oversized_length_is_refused_without_reading_the_body(server):
    # Claims 10 GB, sends none of it: 413 at once (after at most the socket timeout), nothing stored.
    resp = server.raw(b"POST /api/predict?name=a.png HTTP/1.1\r\nHost: x\r\nContent-Length: 10000000000\r\n\r\n",
                      wait=8.0)
    assert status_of(resp) == 413 and "limit" in body_of(resp)["error"]
    assert server.post(png_bytes(), "hand.png")[0] == 200  # still serving


# ----------------------------------------------------------------------------- 2. decompression bombs

def test_image_size_is_read_from_headers_without_decoding():
    img = np.zeros((37, 53, 3), np.uint8)
    for ext in (".png", ".jpg", ".bmp", ".tiff", ".webp"):
        ok, buf = cv2.imencode(ext, img)
        assert ok
        assert image_size(buf.tobytes()) == (53, 37), ext
    ok, buf = cv2.imencode(".webp", img, [cv2.IMWRITE_WEBP_QUALITY, 101])  # lossless VP8L
    assert image_size(buf.tobytes()) == (53, 37)
    assert image_size(bomb_png(20000, 20000)) == (20000, 20000)
    assert image_size(b"\x89PNG\r\n\x1a\n" + b"\x00" * 10) is None
    assert image_size(b"\xff\xd8\xff garbage") is None


def test_decompression_bomb_is_refused_from_its_header(server):
    bomb = bomb_png(4000, 4000)  # 16 MP, 2 KB; the old server decoded it (48 MB) inside the prediction lock
    assert len(bomb) < 200_000
    status, body = server.post(bomb, "bomb.png")
    assert status == 413 and "4000x4000" in body["error"] and "--max-pixels" in body["error"]
    assert server.post(png_bytes(), "hand.png")[0] == 200
    status, info = 200, json.loads(server.raw(b"GET /api/info HTTP/1.0\r\n\r\n").partition(b"\r\n\r\n")[2])
    assert info["max_pixels"] == MAX_PIXELS


def test_pixel_limit_comes_from_the_flag_or_the_environment(monkeypatch):
    from handvis.errors import ConfigError

    monkeypatch.delenv("HANDVIS_MAX_PIXELS", raising=False)
    assert max_pixels_from(None) == 64_000_000
    monkeypatch.setenv("HANDVIS_MAX_PIXELS", "2e6")
    assert max_pixels_from(None) == 2_000_000
    assert max_pixels_from(5000) == 5000
    for bad in ("-1", "abc", "nan"):
        with pytest.raises(ConfigError, match="positive"):
            max_pixels_from(bad)


# ----------------------------------------------------------------------------- 3. parallel requests

def test_fifty_parallel_requests_are_all_answered():
    srv = Server(max_connections=16, max_queue=2, timeout=10.0)
    try:
        data, barrier, results = png_bytes(), threading.Barrier(50), []

        def one():
            barrier.wait()
            try:
                results.append(srv.post(data, "hand.png"))
            except OSError as exc:  # a reset connection: what the old listen backlog of 5 gave
                results.append((type(exc).__name__, {}))
        threads = [threading.Thread(target=one) for _ in range(50)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        codes = [r[0] for r in results]
        assert len(codes) == 50 and set(codes) <= {200, 503}, codes
        assert codes.count(200) >= 1 and codes.count(503) >= 1
        busy = [r[1]["error"] for r in results if r[0] == 503]
        assert all("try again" in e for e in busy)
        assert srv.post(data, "hand.png")[0] == 200
    finally:
        srv.close()


# ----------------------------------------------------------------------------- 4. timeouts and a cap

def test_idle_connections_are_closed_and_capped():
    srv = Server(max_connections=3, timeout=0.5)
    try:
        idle = [socket.create_connection(("127.0.0.1", srv.port), timeout=10) for _ in range(3)]
        time.sleep(0.3)  # the three idle ones hold every slot: one more is answered 503 at once
        resp = srv.raw(b"GET /api/info HTTP/1.0\r\n\r\n", wait=5)
        assert status_of(resp) == 503 and "too many connections" in body_of(resp)["error"]
        for s in idle:  # the server closes a silent connection after its timeout
            assert s.recv(100) == b""
            s.close()
        time.sleep(0.2)
        resp = srv.raw(b"GET /api/info HTTP/1.0\r\n\r\n", wait=5)
        assert status_of(resp) == 200
    finally:
        srv.close()


# ----------------------------------------------------------------------------- 5. bad parameters

@pytest.mark.parametrize("query, words", [
    ("&box=0,0,1e12,1e12", "twice the size"),
    ("&box=200,200,250,250", "outside"),
    ("&box=nan,0,10,10", "box must be"),
    ("&side=X", "side must be"),
])
def test_bad_parameters_are_400_not_500(server, query, words):
    status, body = server.post(png_bytes(), "hand.png", query)
    assert status == 400 and words in body["error"], body


def test_errors_do_not_show_server_paths(server, monkeypatch):
    status, body = server.post(b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 100, "broken.mp4")
    assert status == 400 and "broken.mp4" in body["error"]
    assert "/tmp" not in body["error"] and "handvis_upload" not in body["error"], body

    def boom(*a, **k):
        raise RuntimeError("cannot open /srv/secret/models/net.bin")
    monkeypatch.setattr(server.app.pipeline, "predict_detections", boom)
    status, body = server.post(png_bytes(), "hand.png")
    assert status == 500 and "/srv" not in body["error"] and "secret" not in body["error"]
    assert public_message("bad file /home/alice/data/x.png: y") == "bad file <x.png>: y"


# ----------------------------------------------------------------------------- 6. the queue is bounded by bytes

def _burst(srv: Server, payloads: list[tuple[bytes, str]]) -> list[tuple[int, dict, dict]]:
    """Send every payload at once (one thread each); (status, body, headers) per request, in order."""
    barrier, results = threading.Barrier(len(payloads)), [None] * len(payloads)

    def one(i: int, data: bytes, name: str) -> None:
        barrier.wait()
        conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=60)
        try:
            conn.request("POST", f"/api/predict?name={name}", body=data)
            r = conn.getresponse()
            results[i] = (r.status, json.loads(r.read()), dict(r.getheaders()))
        except OSError as exc:
            results[i] = (type(exc).__name__, {}, {})
        finally:
            conn.close()
    threads = [threading.Thread(target=one, args=(i, d, n)) for i, (d, n) in enumerate(payloads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(90)
    return results


def _settles_to_zero(app, wait: float = 5.0) -> bool:
    """The handler gives its bytes back just after the client has its answer."""
    deadline = time.monotonic() + wait
    while app.queued_bytes and time.monotonic() < deadline:
        time.sleep(0.01)
    return app.queued_bytes == 0


def test_a_burst_of_fifty_small_images_is_served_with_the_default_limits():
    # The count of 16 waiting uploads refused 31 of these 50; small images fit the byte budget.
    srv = Server(timeout=10.0, max_connections=128)  # the defaults of DemoServer and `handvis serve`
    try:
        assert srv.app.max_queue is None and srv.app.max_queue_bytes >= 200_000
        results = _burst(srv, [(png_bytes(), "hand.png")] * 50)
        assert [r[0] for r in results] == [200] * 50, [r[0] for r in results]
        assert _settles_to_zero(srv.app)  # every reservation given back
    finally:
        srv.close()


def test_uploads_over_the_byte_budget_get_503_with_retry_after_and_are_not_kept():
    big = np.random.default_rng(0).integers(0, 256, (200, 160, 3), dtype=np.uint8)  # noise: ~96 KB as PNG
    data = cv2.imencode(".png", big)[1].tobytes()
    assert 60_000 < len(data) < 100_000
    srv = Server(timeout=10.0, max_queue_bytes=250_000)  # room for two of them, not three
    try:
        srv.app._lock.acquire()  # the prediction slot is taken: uploads wait (holding their bytes)
        try:
            results = [None] * 2
            waiting = [threading.Thread(target=lambda i=i: results.__setitem__(i, srv.post(data, "a.png")))
                       for i in range(2)]
            for t in waiting:
                t.start()
            deadline = time.monotonic() + 10
            while srv.app.queued_bytes < 2 * len(data) and time.monotonic() < deadline:
                time.sleep(0.01)
            assert srv.app.queued_bytes == 2 * len(data)
            refused = _burst(srv, [(data, "b.png")] * 3)
            for status, body, headers in refused:
                assert status == 503, status
                assert "try again" in body["error"] and "--max-queue-mb" in body["error"]
                assert headers.get("Retry-After") == "2"
            assert srv.app.queued_bytes == 2 * len(data)  # the refused bodies were dropped, not held
        finally:
            srv.app._lock.release()
        for t in waiting:
            t.join(30)
        assert [r[0] for r in results] == [200, 200]
        assert _settles_to_zero(srv.app)
        assert srv.post(data, "c.png")[0] == 200
    finally:
        srv.close()


def test_a_queue_smaller_than_one_upload_is_refused():
    from handvis.errors import ConfigError

    pipe = HandVisibilityPipeline(fixed_net(), WholeImageDetector())
    with pytest.raises(ConfigError, match="max-queue-mb"):
        DemoApp(pipe, detector_label="x", max_upload_bytes=20 << 20, max_queue_bytes=1 << 20)


def test_the_default_byte_budget_follows_the_free_memory(monkeypatch):
    from handvis.web import queue as S

    monkeypatch.setattr(S, "available_memory", lambda: 400 << 20)
    assert S.default_queue_bytes(20 << 20) == 100 << 20  # a quarter of the free memory
    monkeypatch.setattr(S, "available_memory", lambda: 64 << 30)
    assert S.default_queue_bytes(20 << 20) == 256 << 20
    monkeypatch.setattr(S, "available_memory", lambda: None)
    assert S.default_queue_bytes(20 << 20) == 256 << 20
    monkeypatch.setattr(S, "available_memory", lambda: 8 << 20)
    assert S.default_queue_bytes(20 << 20) == 20 << 20  # never below one largest upload
    assert S.available_memory() is None or S.available_memory() > 0
