"""The web demo: the JSON API directly, then the page in headless Chromium (Playwright).

The browser test needs the Debian packages ``chromium`` (with ``/usr/bin/chromium``) and the
``playwright`` Python package; it never downloads a browser. Without them it is skipped.
"""
from __future__ import annotations

import json
import os
import shutil
import threading
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest
import torch

from handvis.web.server import DemoApp, make_server, sniff
from handvis.detectors import WholeImageDetector
from handvis.models.net import ModelConfig, build_model
from handvis.inference.pipeline import HandVisibilityPipeline

CHROMIUM = os.environ.get("HANDVIS_CHROMIUM", "/usr/bin/chromium")
LAUNCH_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
               "--disable-sync", "--no-first-run"]
LOGITS = torch.linspace(-3, 3, 21)  # the test net's fixed output: probabilities sigmoid(LOGITS)


def fixed_net():
    """The tiny test net with its last layer set so that every crop gives sigmoid(LOGITS)."""
    torch.manual_seed(0)
    net = build_model(ModelConfig(backbone="tiny_cnn"), pretrained=False).eval()
    with torch.no_grad():
        net.head.conv_out.weight.zero_()
        net.head.conv_out.bias.copy_(LOGITS)
    return net


def png_bytes(h=120, w=160) -> bytes:
    img = np.full((h, w, 3), 60, np.uint8)
    cv2.circle(img, (w // 2, h // 2), 30, (140, 172, 224), -1)
    return cv2.imencode(".png", img)[1].tobytes()


@pytest.fixture(scope="module")
def server():
    pipe = HandVisibilityPipeline(fixed_net(), WholeImageDetector())
    app = DemoApp(pipe, detector_label="the whole image as one hand (test)", model_label="test net",
                  max_upload_bytes=200_000, max_video_frames=5)
    srv = make_server(app, "127.0.0.1", 0)
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def post(url, data: bytes, name: str, **params):
    from urllib.parse import urlencode

    req = urllib.request.Request(f"{url}/api/predict?{urlencode({'name': name, **params})}", data=data,
                                 method="POST")
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


# ----------------------------------------------------------------------------------- API

def test_api_predicts_an_image(server):
    status, body = post(server, png_bytes(), "hand.png")
    assert status == 200 and body["kind"] == "image" and (body["width"], body["height"]) == (160, 120)
    assert body["overlay"].startswith("data:image/png;base64,")
    assert body["image"].startswith("data:image/jpeg;base64,")  # the page draws its own overlay on it
    (hand,) = body["hands"]
    np.testing.assert_allclose(hand["visibility"], torch.sigmoid(LOGITS).numpy(), atol=1e-4)
    status, body = post(server, png_bytes(), "hand.png", box="10,10,90,100", side="L")
    assert status == 200 and body["hands"][0]["box"] == [10, 10, 90, 100] and not body["hands"][0]["is_right"]


def test_api_takes_an_upload_with_no_name_by_its_content(server):
    """`curl --data-binary @photo.png .../api/predict` sends no name: the content decides the type."""
    req = urllib.request.Request(f"{server}/api/predict", data=png_bytes(), method="POST",
                                 headers={"Content-Type": "application/octet-stream"})
    with urllib.request.urlopen(req, timeout=30) as r:
        body = json.loads(r.read())
    assert r.status == 200 and body["kind"] == "image" and len(body["hands"]) == 1
    status, body = post(server, b"hello world", "upload")        # no name and no known content: refused
    assert status == 415 and "unsupported" in body["error"]


def test_api_refuses_bad_uploads_with_clear_json(server):
    cases = [
        (b"x" * 300_000, "big.png", 413, "limit"),
        (b"", "empty.png", 400, "empty"),
        (b"hello world", "notes.txt", 415, "unsupported"),
        (b"hello world, not a png", "fake.png", 415, "not a valid png"),
        (b"\x89PNG\r\n\x1a\n" + b"\x00" * 50, "broken.png", 400, "could not be decoded"),
        (b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 100, "broken.mp4", 400, "broken.mp4"),
        (png_bytes(), "hand.png", 400, "box must be"),
    ]
    for data, name, code, words in cases:
        extra = {"box": "5,5,1,1"} if words == "box must be" else {}
        status, body = post(server, data, name, **extra)
        assert status == code and words in body["error"], (name, status, body)
    status, _ = post(server, png_bytes(), "hand.png")  # still serving
    assert status == 200


def test_api_video_is_capped_and_tracked(server, tmp_path):
    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (96, 64))
    for i in range(8):
        w.write(np.full((64, 96, 3), 20 * i, np.uint8))
    w.release()
    status, body = post(server, path.read_bytes(), "v.avi")
    assert status == 200 and body["kind"] == "video" and len(body["frames"]) == 5  # max_video_frames
    assert {h["track_id"] for f in body["frames"] for h in f["hands"]} == {0}
    assert body["frames"][0]["image"].startswith("data:image/jpeg;base64,")  # the page draws the overlay
    assert body["frame_count"] == 8 and body["max_frames"] == 5  # so the page can say "first 5 of 8"


def test_sniff():
    assert sniff(png_bytes()) == "png"
    assert sniff(b"RIFF\x00\x00\x00\x00WEBPVP8 ") == "webp"
    assert sniff(b"\x00\x00\x00\x18ftypisom") == "mp4"
    assert sniff(b"GIF89a") is None


# ----------------------------------------------------------------------------------- browser

def _playwright():
    if not (shutil.which(CHROMIUM) or os.path.exists(CHROMIUM)):
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium; or set HANDVIS_CHROMIUM)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("the playwright Python package is not installed (pip install playwright)")
    return sync_playwright


@pytest.fixture(scope="module")
def browser():
    """One headless Chromium for all page tests (launching it is the slow part)."""
    sync_playwright = _playwright()
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=LAUNCH_ARGS)
        try:
            yield b
        finally:
            b.close()


def test_page_in_headless_chromium(server, browser, tmp_path):
    img = tmp_path / "hand.png"
    img.write_bytes(png_bytes())
    big = tmp_path / "big.png"
    big.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 300_000)
    probs = torch.sigmoid(LOGITS).numpy()
    page = browser.new_page()
    try:
        page.goto(server + "/")
        page.wait_for_function("document.getElementById('detector').textContent.includes('whole image')")
        assert page.is_visible("#hint") and "choose a photo or a short video" in page.inner_text("#hint")
        assert not page.is_visible("#canvas")
        page.set_input_files("#file", str(img))
        page.wait_for_selector("#joints tbody tr", timeout=15000)
        assert not page.is_visible("#hint") and page.is_visible("#canvas") and page.is_visible("#legend")
        assert "R/L = right/left hand" in " ".join(page.inner_text("#legend").split())
        assert page.locator("#joints tbody tr").count() == 21
        assert page.evaluate("document.getElementById('overlay').naturalWidth") == 160
        assert page.locator("#joints tbody tr").nth(0).inner_text().split("\t")[1].strip() == "wrist"

        def count_at(thr: float) -> int:
            page.evaluate(f"""() => {{ const s = document.getElementById('threshold');
                s.value = {thr}; s.dispatchEvent(new Event('input')); }}""")
            return int(page.get_attribute("#visible-count", "data-count"))

        assert count_at(0.5) == int((probs >= 0.5).sum())
        assert count_at(0.9) == int((probs >= 0.9).sum())
        assert count_at(0.0) == 21
        assert page.locator("#joints td.no").count() == 0
        assert count_at(0.99) == 0

        # an upload over the limit: the page shows the error, the server lives on
        page.set_input_files("#file", str(big))
        page.wait_for_function("document.getElementById('error').textContent.length > 0")
        assert "limit" in page.inner_text("#error")
        page.set_input_files("#file", str(img))
        page.wait_for_function("document.getElementById('error').textContent === ''")
        # a file the server refuses: its JSON error appears on the page
        fake = tmp_path / "fake.png"
        fake.write_bytes(b"hello, not an image")
        page.set_input_files("#file", str(fake))
        page.wait_for_function("document.getElementById('error').textContent.length > 0")
        assert "not a valid png" in page.inner_text("#error")
    finally:
        page.close()


# ------------------------------------------------------------------------- overlay drawn by the page

def _grid_keypoints():
    """21 joints on a 7x3 grid, 14 px apart, inside the box (20, 10, 140, 110)."""
    return np.array([[30 + 14 * (j % 7), 30 + 25 * (j // 7)] for j in range(21)], float)


class BrightFrameDetector:
    """One hand with keypoints in frames brighter than 40 on average; none in dark frames."""

    def __call__(self, image_rgb, name=None):
        from handvis.detectors import Detection

        if image_rgb.mean() < 40:
            return []
        return [Detection(np.array([20, 10, 140, 110.0]), True, 0.9, keypoints=_grid_keypoints())]


@pytest.fixture(scope="module")
def keypoint_server():
    pipe = HandVisibilityPipeline(fixed_net(), BrightFrameDetector())
    app = DemoApp(pipe, detector_label="a test detector", model_label="test net", max_video_frames=4)
    srv = make_server(app, "127.0.0.1", 0)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def _pixel(page, x, y):
    return page.evaluate(f"Array.from(document.getElementById('canvas').getContext('2d')"
                         f".getImageData({x}, {y}, 1, 1).data.slice(0, 3))")


def test_threshold_slider_redraws_the_overlay(keypoint_server, browser, tmp_path):
    """Joint 20 (p = 0.95) is a filled blue disc at threshold 0.5 and a hollow ring at 0.99."""
    img = tmp_path / "hand.png"
    img.write_bytes(png_bytes())
    x, y = _grid_keypoints()[20].astype(int)
    p20 = float(torch.sigmoid(LOGITS[20]))
    from handvis.inference.overlays import vis_color

    page = browser.new_page()
    try:
        page.goto(keypoint_server + "/")
        page.set_input_files("#file", str(img))
        page.wait_for_function("document.getElementById('canvas').dataset.threshold === '0.50'", timeout=15000)
        assert page.evaluate("document.getElementById('canvas').width") == 160
        disc = np.array(_pixel(page, x, y))
        assert np.abs(disc - vis_color(p20)).max() <= 3, disc  # filled in the colour of p = 0.95
        before = page.evaluate("document.getElementById('canvas').toDataURL()")
        page.evaluate("""() => { const s = document.getElementById('threshold');
            s.value = 0.99; s.dispatchEvent(new Event('input')); }""")
        page.wait_for_function("document.getElementById('canvas').dataset.threshold === '0.99'")
        ring = np.array(_pixel(page, x, y))
        assert ring.max() < 45, ring  # the centre now shows the (dimmed) grey image: a ring
        assert page.evaluate("document.getElementById('canvas').toDataURL()") != before
        assert int(page.get_attribute("#visible-count", "data-count")) == 0
    finally:
        page.close()


def test_video_opens_on_a_frame_with_hands_and_says_how_many_frames(keypoint_server, browser, tmp_path):
    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (160, 120))
    for i in range(6):  # frames 0 and 1 dark (no hand), then bright
        w.write(np.full((120, 160, 3), 10 if i < 2 else 120, np.uint8))
    w.release()
    page = browser.new_page()
    try:
        page.goto(keypoint_server + "/")
        page.set_input_files("#file", str(path))
        page.wait_for_selector("#joints tbody tr", timeout=30000)
        assert page.evaluate("document.getElementById('frame').value") == "2"  # the first frame with a hand
        status = page.inner_text("#status")
        assert "first 4 of 6 frames" in status and "--max-frames" in status and "hands in 2 of them" in status
    finally:
        page.close()


def test_the_whole_image_label_names_the_side_the_page_chose():
    pipe = HandVisibilityPipeline(fixed_net(), WholeImageDetector())
    app = DemoApp(pipe, detector_label="the whole image as one right hand (enter a box to choose one)")
    img = cv2.imdecode(np.frombuffer(png_bytes(), np.uint8), cv2.IMREAD_COLOR)[..., ::-1].copy()
    (hand,), label = app._hands(img, "a.png", None, False)
    assert not hand.is_right and "one left hand" in label
    (hand,), label = app._hands(img, "a.png", None, True)
    assert hand.is_right and "one right hand" in label


def test_other_methods_get_json_errors_not_html(server):
    for method in ("PUT", "DELETE"):
        req = urllib.request.Request(f"{server}/api/predict", data=b"x", method=method)
        with pytest.raises(urllib.error.HTTPError) as exc:
            urllib.request.urlopen(req, timeout=10)
        assert exc.value.code == 405 and "is not supported" in json.loads(exc.value.read())["error"]
    with pytest.raises(urllib.error.HTTPError) as exc:
        urllib.request.urlopen(f"{server}/api/predict", timeout=10)  # a GET of the POST endpoint
    assert exc.value.code == 405 and "POST the file" in json.loads(exc.value.read())["error"]
    with urllib.request.urlopen(urllib.request.Request(f"{server}/api/info", method="HEAD"), timeout=10) as r:
        assert r.status == 200 and r.headers["Content-Type"] == "application/json"
