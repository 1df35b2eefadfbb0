"""The web demo: upload an image or a short video, see the overlay and a per-joint table.

A small JSON API on the standard library's ThreadingHTTPServer plus one static page
(src/handvis/web/index.html): no extra dependency, works offline, no CDN. Routes:

- ``GET /``: the page;
- ``GET /api/info``: model, detector, limits, joint names;
- ``POST /api/predict?name=FILE[&box=x0,y0,x1,y1&side=R|L]``: the raw file as the body;
  answers JSON with the overlay (a data URL) and the hands; errors are JSON
  ``{"error": message}`` with a 4xx status, never a crashed server.

Limits, so that whoever can reach the server cannot exhaust it (docs/reliability.md):
a request needs a Content-Length no larger than ``max_upload_bytes`` (missing,
negative or chunked bodies are refused before anything is read); an image's
pixel count is read from its header and refused above ``max_pixels`` before it
is decoded; the uploads being received or waiting for the one prediction slot
hold at most ``max_queue_bytes`` between them (default 256 MB, or a quarter of the
available memory where that is less), reserved from their Content-Length before
a byte is read (one more gets 503 with Retry-After), so a burst of small images is
served and a flood of large ones cannot exhaust memory; at most ``max_connections``
connections are open at once (more get 503); a connection idle for ``timeout``
seconds is closed. Error messages never show server paths.

Hands come from MediaPipe when it is installed, else the whole image is one hand
box (the page says which); a box typed on the page overrides both.
"""
from __future__ import annotations

import base64
import json
import re
import socket
import tempfile
import threading
import traceback
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlparse

import cv2
import numpy as np

from handvis.detectors.base import Detection, WholeImageDetector
from handvis.errors import HandvisError
from handvis.io.imagesize import DEFAULT_MAX_PIXELS, image_kind, image_size
from handvis.joints import JOINT_NAMES, VISIBLE_THRESHOLD
from handvis.inference.pipeline import HandVisibilityPipeline
from handvis.web.queue import UploadQueue

WEB_DIR = Path(__file__).resolve().parent  # index.html lies beside this module
IMAGE_TYPES = {".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg", ".webp": "webp", ".bmp": "bmp"}
VIDEO_TYPES = {".mp4": "mp4", ".mov": "mp4", ".m4v": "mp4", ".avi": "avi"}


class UploadError(Exception):
    """A bad upload: answered with ``status`` and a JSON error message."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


def sniff(data: bytes) -> str | None:
    """The container type from the first bytes: an image kind of ``imagesize.image_kind``, mp4, avi, or None."""
    if data[:4] == b"RIFF" and data[8:12] == b"AVI ":
        return "avi"
    if data[4:8] == b"ftyp":
        return "mp4"
    return image_kind(data)


def _data_url(image_rgb: np.ndarray, fmt: str = ".png", quality: int = 85) -> str:
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if fmt == ".jpg" else []
    ok, buf = cv2.imencode(fmt, cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), params)
    mime = "image/jpeg" if fmt == ".jpg" else "image/png"
    return f"data:{mime};base64," + base64.b64encode(buf.tobytes()).decode("ascii")


class DemoApp:
    """Everything the server does, without HTTP (so it is testable on its own).

    Args:
        pipeline: a HandVisibilityPipeline (its detector is used unless a box is given).
        detector_label: how the page describes where boxes come from.
        max_upload_bytes: larger bodies are refused with 413.
        max_video_frames: videos are cut after this many processed frames.
        max_pixels: images (and video frames) with more pixels are refused with 413, from the header.
        max_queue_bytes: the uploads being received, waiting or predicted hold at most this many
            bytes between them (reserved from each Content-Length before its body is read); one
            more is answered 503 with Retry-After. Default :func:`default_queue_bytes`.
        max_queue: optionally also a count: at most this many uploads wait for the prediction
            slot (None: the bytes and the connection cap bound them).
        timeout: seconds a connection may stay silent (idle keep-alive or a stalled upload).
    """

    def __init__(self, pipeline: HandVisibilityPipeline, *, detector_label: str, model_label: str = "",
                 max_upload_bytes: int = 20 << 20, max_video_frames: int = 60, threshold: float = VISIBLE_THRESHOLD,
                 max_pixels: int = DEFAULT_MAX_PIXELS, max_queue: int | None = None,
                 max_queue_bytes: int | None = None, timeout: float = 30.0):
        from handvis._check import check_int  # noqa: PLC0415

        self.pipeline = pipeline
        self.detector_label = detector_label
        self.model_label = model_label
        self.max_upload_bytes = int(max_upload_bytes)
        self.max_video_frames = int(max_video_frames)
        self.threshold = float(threshold)
        self.max_pixels = int(max_pixels)
        self.max_queue = None if max_queue is None else check_int(max_queue, "max_queue", minimum=0)
        self.queue = UploadQueue(max_queue_bytes, self.max_upload_bytes)  # the bytes held, reserved per upload
        self.max_queue_bytes = self.queue.budget
        self.timeout = float(timeout)
        self._lock = threading.Lock()  # one prediction at a time: bounded memory, detectors are not thread-safe
        # The prediction slot plus the waiting room (when counted): a full one answers 503 at once.
        self._slots = None if self.max_queue is None else threading.BoundedSemaphore(1 + self.max_queue)

    @property
    def queued_bytes(self) -> int:
        """Bytes reserved by the uploads being received, waiting or predicted."""
        return self.queue.held

    def info(self) -> dict[str, Any]:
        return {"model": self.model_label, "detector": self.detector_label,
                "max_upload_mb": round(self.max_upload_bytes / (1 << 20), 3), "max_upload_bytes": self.max_upload_bytes,
                "max_video_frames": self.max_video_frames, "threshold": self.threshold,
                "max_pixels": self.max_pixels, "max_queue_mb": round(self.max_queue_bytes / (1 << 20), 3),
                "joint_names": list(JOINT_NAMES), "image_types": sorted(IMAGE_TYPES), "video_types": sorted(VIDEO_TYPES)}

    def predict(self, data: bytes, name: str, query: dict[str, str]) -> dict[str, Any]:
        """Answer one upload; raises UploadError for anything the user can fix."""
        if len(data) > self.max_upload_bytes:
            raise UploadError(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, self._too_large(len(data)))
        if not data:
            raise UploadError(HTTPStatus.BAD_REQUEST, "the upload is empty")
        ext = Path(name).suffix.lower()
        kind = sniff(data)
        if not ext and kind is not None:
            # no file name (a plain `curl --data-binary @photo.jpg .../api/predict`): the content says
            ext = next(e for types in (IMAGE_TYPES, VIDEO_TYPES) for e, k in types.items() if k == kind)
            name = f"{name}{ext}"
        if ext not in IMAGE_TYPES and ext not in VIDEO_TYPES:
            raise UploadError(HTTPStatus.UNSUPPORTED_MEDIA_TYPE,
                              f"'{name}': unsupported file type; images: {', '.join(sorted(IMAGE_TYPES))}; "
                              f"videos: {', '.join(sorted(VIDEO_TYPES))}")
        expected = IMAGE_TYPES.get(ext) or VIDEO_TYPES.get(ext)
        if kind != expected:
            raise UploadError(HTTPStatus.UNSUPPORTED_MEDIA_TYPE,
                              f"'{name}' is not a valid {ext[1:]} file (its content looks like {kind or 'neither'})")
        box = _parse_box(query.get("box"))
        side = str(query.get("side", "R")).strip().upper()
        if side not in ("R", "L", "RIGHT", "LEFT"):
            raise UploadError(HTTPStatus.BAD_REQUEST, f"side must be R or L, got '{query.get('side')}'")
        is_right = side.startswith("R")
        if ext in IMAGE_TYPES:
            size = image_size(data)  # from the header: a decompression bomb is refused before it is decoded
            if size is None or min(size) <= 0:
                raise UploadError(HTTPStatus.BAD_REQUEST, f"'{name}' could not be decoded as an image "
                                                          "(its header gives no size)")
            width, height = size
            if width * height > self.max_pixels:
                raise UploadError(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                                  f"'{name}' is {width}x{height} = {width * height / 1e6:.1f} megapixels; the limit "
                                  f"is {self.max_pixels / 1e6:.1f} (handvis serve --max-pixels)")
            if box is not None:
                _check_box_fits(box, width, height)
        if self._slots is not None and not self._slots.acquire(blocking=False):
            raise UploadError(HTTPStatus.SERVICE_UNAVAILABLE,
                              f"the server is busy ({self.max_queue} uploads waiting, --max-queue); try again in a "
                              "moment")
        try:
            with self._lock:
                if ext in IMAGE_TYPES:
                    return self._image(data, name, box, is_right)
                return self._video(data, name, ext, box, is_right)
        finally:
            if self._slots is not None:
                self._slots.release()

    def _too_large(self, n: int) -> str:
        return (f"the upload is {n / (1 << 20):.1f} MB; the limit is {self.max_upload_bytes / (1 << 20):.1f} MB "
                f"(--max-upload-mb)")

    def _hands(self, image: np.ndarray, name: str, box, is_right: bool):
        if box is not None:
            dets = [[Detection(box, is_right, 1.0, extra={"source": "user box"})]]
            try:
                return self.pipeline.predict_detections([image], dets)[0], "the box you entered"
            except HandvisError as exc:
                raise UploadError(HTTPStatus.BAD_REQUEST, str(exc)) from None
        if isinstance(self.pipeline.detector, WholeImageDetector):  # the page's side choice applies
            dets = [WholeImageDetector(is_right=is_right)(image)]
            label = self.detector_label.replace("one right hand", f"one {'right' if is_right else 'left'} hand")
            return self.pipeline.predict_detections([image], dets)[0], label
        return self.pipeline(image, name=name), self.detector_label

    def _image(self, data: bytes, name: str, box, is_right: bool) -> dict[str, Any]:
        from handvis.inference.overlays import draw_hands  # noqa: PLC0415

        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise UploadError(HTTPStatus.BAD_REQUEST, f"'{name}' could not be decoded as an image")
        image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        hands, source = self._hands(image, name, box, is_right)
        return {"kind": "image", "file": name, "width": image.shape[1], "height": image.shape[0],
                "boxes_from": source, "overlay": _data_url(draw_hands(image, hands, threshold=self.threshold)),
                "image": _data_url(image, ".jpg", 92),  # the page draws the overlay itself (threshold slider)
                "hands": [h.to_dict(self.threshold) for h in hands]}

    def _video(self, data: bytes, name: str, ext: str, box, is_right: bool) -> dict[str, Any]:
        from handvis.errors import ImageReadError  # noqa: PLC0415
        from handvis.inference.tracking import HandTracker  # noqa: PLC0415
        from handvis.inference.video import read_frames, video_info  # noqa: PLC0415

        with tempfile.TemporaryDirectory(prefix="handvis_upload_") as tmp:
            path = Path(tmp) / f"upload{ext}"
            path.write_bytes(data)
            frames, tracker, source, error = [], HandTracker(smoothing=0.5), self.detector_label, None
            try:
                info = video_info(path)
                fps, frame_count = info.fps, info.frame_count
                if info.width * info.height > self.max_pixels:
                    raise UploadError(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                                      f"'{name}': frames of {info.width}x{info.height} pixels exceed the limit of "
                                      f"{self.max_pixels / 1e6:.1f} megapixels (handvis serve --max-pixels)")
                if box is not None:
                    _check_box_fits(box, info.width, info.height)
                for index, frame in read_frames(path, max_frames=self.max_video_frames):
                    hands, source = self._hands(frame, f"{name}#{index}", box, is_right)
                    tracker.update(hands)
                    frames.append({"frame": index, "time": round(index / fps, 3),
                                   "image": _data_url(frame, ".jpg"),  # the page draws the overlay (half the bytes)
                                   "hands": [h.to_dict(self.threshold) for h in hands]})
            except ImageReadError as exc:
                if not frames:
                    raise UploadError(HTTPStatus.BAD_REQUEST,
                                      f"'{name}': {str(exc).replace(str(path), 'the upload')}") from None
                error = f"decoding stopped early; showing the first {len(frames)} frames"
            return {"kind": "video", "file": name, "fps": fps, "boxes_from": source, "frames": frames,
                    "frame_count": frame_count, "max_frames": self.max_video_frames, "warning": error}


def _parse_box(text: str | None):
    if text is None or not str(text).strip():
        return None
    try:
        vals = [float(v) for v in str(text).replace(" ", ",").split(",") if v]
    except ValueError:
        vals = []
    if len(vals) != 4 or not np.all(np.isfinite(vals)) or vals[2] <= vals[0] or vals[3] <= vals[1]:
        raise UploadError(HTTPStatus.BAD_REQUEST, f"box must be x0,y0,x1,y1 with x1 > x0 and y1 > y0, got '{text}'")
    return np.array(vals, np.float64)


def _check_box_fits(box: np.ndarray, width: int, height: int) -> None:
    """Refuse a box that misses the image or is far larger than it (its crop canvas would be huge)."""
    x0, y0, x1, y1 = box
    limit = 2 * max(width, height)
    if x1 - x0 > limit or y1 - y0 > limit:
        raise UploadError(HTTPStatus.BAD_REQUEST, f"box {box.tolist()} is more than twice the size of the "
                                                  f"{width}x{height} image")
    if x1 <= 0 or y1 <= 0 or x0 >= width or y0 >= height:
        raise UploadError(HTTPStatus.BAD_REQUEST, f"box {box.tolist()} lies entirely outside the "
                                                  f"{width}x{height} image")


_PATH = re.compile(r"(?<![\w.])(?:[A-Za-z]:)?(?:[\\/][\w.\-~+@]+)+[\\/]?")


def public_message(text: str) -> str:
    """An error message without server paths: every absolute path is cut down to its last part."""
    def last_part(m: re.Match) -> str:
        parts = [p for p in re.split(r"[\\/]", m.group(0)) if p]
        return f"<{parts[-1]}>" if parts else m.group(0)
    return _PATH.sub(last_part, text)


def make_handler(app: DemoApp):
    """A request handler class bound to ``app``."""

    class Handler(BaseHTTPRequestHandler):
        server_version = "handvis"
        timeout = app.timeout  # seconds a read may wait: an idle or slow client cannot hold a thread forever
        quiet = True

        def log_message(self, fmt, *args):  # keep the terminal quiet; errors are answered as JSON
            if not self.quiet:
                super().log_message(fmt, *args)

        def _send(self, status: int, body: bytes, ctype: str) -> None:
            self.send_response(status)
            if status == HTTPStatus.SERVICE_UNAVAILABLE:
                self.send_header("Retry-After", "2")
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, status: int, obj: Any) -> None:
            self._send(status, json.dumps(obj).encode("utf-8"), "application/json")

        def do_GET(self):  # noqa: N802 (http.server's naming)
            route = urlparse(self.path).path
            if route in ("/", "/index.html"):
                self._send(HTTPStatus.OK, (WEB_DIR / "index.html").read_bytes(), "text/html; charset=utf-8")
            elif route == "/api/info":
                self._json(HTTPStatus.OK, app.info())
            elif route == "/favicon.ico":
                self._send(HTTPStatus.NO_CONTENT, b"", "image/x-icon")
            elif route == "/api/predict":
                self._json(HTTPStatus.METHOD_NOT_ALLOWED, {"error": "POST the file to /api/predict?name=FILE"})
            else:
                self._json(HTTPStatus.NOT_FOUND, {"error": f"no such page: {route}"})

        def _not_allowed(self) -> None:  # the documented {"error": ...} JSON, not http.server's HTML page
            self.close_connection = True  # a body it may have sent is not read
            self._json(HTTPStatus.METHOD_NOT_ALLOWED, {"error": f"{self.command} is not supported: GET the page "
                                                                "or /api/info, POST to /api/predict"})

        do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _not_allowed  # noqa: N815

        def do_HEAD(self):  # noqa: N802 (headers only: the status and type a GET would give)
            route = urlparse(self.path).path
            ok = route in ("/", "/index.html", "/api/info")
            self.send_response(HTTPStatus.OK if ok else HTTPStatus.NOT_FOUND)
            self.send_header("Content-Type", "text/html; charset=utf-8" if route in ("/", "/index.html")
                             else "application/json")
            self.send_header("Content-Length", "0")
            self.end_headers()

        def do_POST(self):  # noqa: N802
            url = urlparse(self.path)
            if url.path != "/api/predict":
                self._refuse(HTTPStatus.NOT_FOUND, f"no such endpoint: {url.path}")
                return
            query = {k: v[-1] for k, v in parse_qs(url.query).items()}
            # The length is checked before a byte of the body is read: a missing, negative or chunked
            # length would make rfile.read take everything the client sends.
            if "chunked" in self.headers.get("Transfer-Encoding", "").lower():
                self._refuse(HTTPStatus.LENGTH_REQUIRED, "chunked uploads are not supported; send a Content-Length")
                return
            raw = self.headers.get("Content-Length")
            if raw is None:
                self._refuse(HTTPStatus.LENGTH_REQUIRED, "the upload needs a Content-Length")
                return
            try:
                length = int(raw.strip())
            except ValueError:
                length = -1
            if length < 0 or not raw.strip().isdigit():
                self._refuse(HTTPStatus.BAD_REQUEST, f"bad Content-Length {raw[:40]!r}")
                return
            if length > app.max_upload_bytes:
                self._drain(length, limit=min(app.max_upload_bytes, 1 << 24))
                self._json(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, {"error": app._too_large(length)})
                return
            # Memory for the body is reserved before it is read: the uploads held at once fit the budget.
            if not app.queue.reserve(length):
                message = app.queue.busy_message()
                self._drain(length, limit=min(length, 1 << 24))  # read and dropped, never kept
                self._json(HTTPStatus.SERVICE_UNAVAILABLE, {"error": message})
                return
            try:
                self._answer(length, query)
            finally:
                app.queue.release(length)

        def _answer(self, length: int, query: dict[str, str]) -> None:
            data = self.rfile.read(length)
            if len(data) < length:  # the client went away (or timed out) mid-upload
                self.close_connection = True
                return
            try:
                self._json(HTTPStatus.OK, app.predict(data, query.get("name", "upload"), query))
            except UploadError as exc:
                self._json(exc.status, {"error": public_message(str(exc))})
            except HandvisError as exc:
                self._json(HTTPStatus.BAD_REQUEST, {"error": public_message(str(exc))})
            except Exception:  # a bug: answer it without details, keep serving, log the traceback here
                traceback.print_exc()
                self._json(HTTPStatus.INTERNAL_SERVER_ERROR,
                           {"error": "internal error (the traceback is in the server's log)"})

        def _refuse(self, status: int, message: str) -> None:
            """Answer an error and close: the body (if any) was not read, so the connection cannot be reused."""
            self.close_connection = True
            self._json(status, {"error": message})

        def _drain(self, length: int, limit: int) -> None:
            """Read and drop up to ``limit`` bytes of a refused body so a browser sees the answer, not a reset."""
            left = min(length, limit)
            try:
                while left > 0:
                    chunk = self.rfile.read(min(left, 1 << 20))
                    if not chunk:
                        break
                    left -= len(chunk)
            except OSError:  # a timeout: answer anyway
                pass
            self.close_connection = True

    return Handler


class DemoServer(ThreadingHTTPServer):
    """ThreadingHTTPServer with a deep listen backlog and a cap on open connections.

    A connection beyond ``max_connections`` is answered 503 at once and closed,
    so a flood costs one short write each, not a thread each.
    """

    daemon_threads = True
    request_queue_size = 128  # the listen backlog (the standard library's 5 resets bursts of connections)

    def __init__(self, address, handler, *, max_connections: int = 128):
        self.max_connections = int(max_connections)
        self._open = threading.BoundedSemaphore(self.max_connections)
        super().__init__(address, handler)

    def process_request(self, request, client_address):
        if not self._open.acquire(blocking=False):
            self._busy(request)
            return
        try:
            super().process_request(request, client_address)
        except Exception:
            self._open.release()
            raise

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._open.release()

    @staticmethod
    def _busy(request: socket.socket) -> None:
        body = json.dumps({"error": "too many connections; try again in a moment"}).encode()
        head = (f"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                f"Content-Length: {len(body)}\r\nRetry-After: 2\r\nConnection: close\r\n\r\n").encode()
        try:
            request.settimeout(1.0)
            request.sendall(head + body)
            request.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        finally:
            request.close()


def make_server(app: DemoApp, host: str = "127.0.0.1", port: int = 7860, *,
                max_connections: int = 128) -> DemoServer:
    """A ready server (port 0 picks a free port: read ``server.server_address``)."""
    return DemoServer((host, port), make_handler(app), max_connections=max_connections)


def default_detector(kind: str = "auto"):
    """(detector, label for the page): MediaPipe when installed ('auto'), else the whole image."""
    from handvis.detectors import (BodyGuidedHandsDetector, MediaPipeHandsDetector, default_detector_kind,  # noqa: PLC0415
                            mediapipe_available)
    from handvis.errors import ConfigError  # noqa: PLC0415

    if kind == "auto":  # the one default of handvis.detectors; without a detector, the whole image
        try:
            kind = default_detector_kind()
        except ConfigError:
            kind = "auto"
    if kind == "mediapipe" and mediapipe_available():
        return MediaPipeHandsDetector(static_image_mode=True), "MediaPipe Hands"
    if kind == "body" and mediapipe_available():
        return BodyGuidedHandsDetector(), "MediaPipe Hands around MediaPipe Pose's wrists"
    if kind in ("mediapipe", "body"):
        from handvis.detectors.mediapipe_hands import INSTALL_HINT  # noqa: PLC0415

        raise ConfigError(INSTALL_HINT, field="--detector")
    label = "the whole image as one right hand (no hand detector installed; enter a box to choose one)"
    if kind == "whole":
        label = "the whole image as one right hand (enter a box to choose one)"
    return WholeImageDetector(), label
