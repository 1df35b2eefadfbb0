"""The web demo: upload an image or a short video, see the overlay and a per-joint table.

A small JSON API on the standard library's ThreadingHTTPServer plus one static page
(src/handvis/web/index.html): no extra dependency, works offline, no CDN. Routes:

- ``GET /``: the page;
- ``GET /api/info``: model, detector, limits, joint names;
- ``POST /api/predict?name=FILE[&box=x0,y0,x1,y1&side=R|L]``: the raw file as the body;
  answers JSON with the overlay (a data URL) and the hands; errors are JSON
  ``{"error": message}`` with a 4xx status, never a crashed server.

Hands come from MediaPipe when it is installed, else the whole image is one hand
box (the page says which); a box typed on the page overrides both.
"""
from __future__ import annotations

import base64
import json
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

from .detectors.base import Detection, WholeImageDetector
from .errors import HandvisError
from .joints import JOINT_NAMES
from .pipeline import HandVisibilityPipeline

WEB_DIR = Path(__file__).resolve().parent / "web"
IMAGE_TYPES = {".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg", ".webp": "webp", ".bmp": "bmp"}
VIDEO_TYPES = {".mp4": "mp4", ".mov": "mp4", ".m4v": "mp4", ".avi": "avi"}


class UploadError(Exception):
    """A bad upload: answered with ``status`` and a JSON error message."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


def sniff(data: bytes) -> str | None:
    """The container type from the first bytes: png, jpeg, webp, bmp, mp4, avi, or None."""
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if data.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    if data[:4] == b"RIFF" and data[8:12] == b"AVI ":
        return "avi"
    if data.startswith(b"BM"):
        return "bmp"
    if data[4:8] == b"ftyp":
        return "mp4"
    return None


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
    """

    def __init__(self, pipeline: HandVisibilityPipeline, *, detector_label: str, model_label: str = "",
                 max_upload_bytes: int = 20 << 20, max_video_frames: int = 60, threshold: float = 0.5):
        self.pipeline = pipeline
        self.detector_label = detector_label
        self.model_label = model_label
        self.max_upload_bytes = int(max_upload_bytes)
        self.max_video_frames = int(max_video_frames)
        self.threshold = float(threshold)
        self._lock = threading.Lock()  # one prediction at a time: bounded memory, detectors are not thread-safe

    def info(self) -> dict[str, Any]:
        return {"model": self.model_label, "detector": self.detector_label,
                "max_upload_mb": round(self.max_upload_bytes / (1 << 20), 3), "max_upload_bytes": self.max_upload_bytes,
                "max_video_frames": self.max_video_frames, "threshold": self.threshold,
                "joint_names": list(JOINT_NAMES), "image_types": sorted(IMAGE_TYPES), "video_types": sorted(VIDEO_TYPES)}

    def predict(self, data: bytes, name: str, query: dict[str, str]) -> dict[str, Any]:
        """Answer one upload; raises UploadError for anything the user can fix."""
        if len(data) > self.max_upload_bytes:
            raise UploadError(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, self._too_large(len(data)))
        if not data:
            raise UploadError(HTTPStatus.BAD_REQUEST, "the upload is empty")
        ext = Path(name).suffix.lower()
        kind = sniff(data)
        if ext not in IMAGE_TYPES and ext not in VIDEO_TYPES:
            raise UploadError(HTTPStatus.UNSUPPORTED_MEDIA_TYPE,
                              f"'{name}': unsupported file type; images: {', '.join(sorted(IMAGE_TYPES))}; "
                              f"videos: {', '.join(sorted(VIDEO_TYPES))}")
        expected = IMAGE_TYPES.get(ext) or VIDEO_TYPES.get(ext)
        if kind != expected:
            raise UploadError(HTTPStatus.UNSUPPORTED_MEDIA_TYPE,
                              f"'{name}' is not a valid {ext[1:]} file (its content looks like {kind or 'neither'})")
        box = _parse_box(query.get("box"))
        is_right = str(query.get("side", "R")).upper().startswith("R")
        with self._lock:
            if ext in IMAGE_TYPES:
                return self._image(data, name, box, is_right)
            return self._video(data, name, ext, box, is_right)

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
            return self.pipeline.predict_detections([image], dets)[0], self.detector_label
        return self.pipeline(image, name=name), self.detector_label

    def _image(self, data: bytes, name: str, box, is_right: bool) -> dict[str, Any]:
        from .viz import draw_hands  # noqa: PLC0415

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
        from .errors import ImageReadError  # noqa: PLC0415
        from .tracking import HandTracker  # noqa: PLC0415
        from .video import read_frames, video_info  # noqa: PLC0415

        with tempfile.TemporaryDirectory(prefix="handvis_upload_") as tmp:
            path = Path(tmp) / f"upload{ext}"
            path.write_bytes(data)
            frames, tracker, source, error = [], HandTracker(smoothing=0.5), self.detector_label, None
            try:
                meta = video_info(path)
                fps, frame_count = meta.fps, meta.frame_count
                for index, frame in read_frames(path, max_frames=self.max_video_frames):
                    hands, source = self._hands(frame, f"{name}#{index}", box, is_right)
                    tracker.update(hands)
                    frames.append({"frame": index, "time": round(index / fps, 3),
                                   "image": _data_url(frame, ".jpg"),  # the page draws the overlay (half the bytes)
                                   "hands": [h.to_dict(self.threshold) for h in hands]})
            except ImageReadError as exc:
                if not frames:
                    raise UploadError(HTTPStatus.BAD_REQUEST, f"'{name}': {exc}") from None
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


def make_handler(app: DemoApp):
    """A request handler class bound to ``app``."""

    class Handler(BaseHTTPRequestHandler):
        server_version = "handvis"
        quiet = True

        def log_message(self, fmt, *args):  # keep the terminal quiet; errors are answered as JSON
            if not self.quiet:
                super().log_message(fmt, *args)

        def _send(self, status: int, body: bytes, ctype: str) -> None:
            self.send_response(status)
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
            else:
                self._json(HTTPStatus.NOT_FOUND, {"error": f"no such page: {route}"})

        def do_POST(self):  # noqa: N802
            url = urlparse(self.path)
            if url.path != "/api/predict":
                self._json(HTTPStatus.NOT_FOUND, {"error": f"no such endpoint: {url.path}"})
                return
            query = {k: v[-1] for k, v in parse_qs(url.query).items()}
            try:
                length = int(self.headers.get("Content-Length", ""))
            except ValueError:
                self._json(HTTPStatus.LENGTH_REQUIRED, {"error": "the upload needs a Content-Length"})
                return
            if length > app.max_upload_bytes:
                self._drain(length)
                self._json(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, {"error": app._too_large(length)})
                return
            data = self.rfile.read(length)
            try:
                self._json(HTTPStatus.OK, app.predict(data, query.get("name", "upload"), query))
            except UploadError as exc:
                self._json(exc.status, {"error": str(exc)})
            except HandvisError as exc:
                self._json(HTTPStatus.BAD_REQUEST, {"error": str(exc)})
            except Exception as exc:  # a bug: answer it, keep serving, log the traceback
                traceback.print_exc()
                self._json(HTTPStatus.INTERNAL_SERVER_ERROR, {"error": f"internal error: {type(exc).__name__}: {exc}"})

        def _drain(self, length: int, limit: int = 1 << 30) -> None:
            """Read and drop a refused body so the browser sees our answer, not a reset."""
            left = min(length, limit)
            while left > 0:
                chunk = self.rfile.read(min(left, 1 << 20))
                if not chunk:
                    break
                left -= len(chunk)
            if length > limit:
                self.close_connection = True

    return Handler


def make_server(app: DemoApp, host: str = "127.0.0.1", port: int = 7860) -> ThreadingHTTPServer:
    """A ready server (port 0 picks a free port: read ``server.server_address``)."""
    server = ThreadingHTTPServer((host, port), make_handler(app))
    server.daemon_threads = True
    return server


def default_detector(kind: str = "auto"):
    """(detector, label for the page): MediaPipe when installed ('auto'), else the whole image."""
    from .detectors import MediaPipeHandsDetector, mediapipe_available  # noqa: PLC0415

    if kind in ("auto", "mediapipe") and mediapipe_available():
        return MediaPipeHandsDetector(static_image_mode=True), "MediaPipe Hands"
    if kind == "mediapipe":
        from .errors import ConfigError  # noqa: PLC0415

        from .detectors.mediapipe_hands import INSTALL_HINT  # noqa: PLC0415

        raise ConfigError(INSTALL_HINT, field="--detector")
    label = "the whole image as one right hand (no hand detector installed; enter a box to choose one)"
    if kind == "whole":
        label = "the whole image as one right hand (enter a box to choose one)"
    return WholeImageDetector(), label
