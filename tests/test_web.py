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

from handvis.app import DemoApp, make_server, sniff
from handvis.detectors import WholeImageDetector
from handvis.models.net import ModelConfig, build_model
from handvis.pipeline import HandVisibilityPipeline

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
    (hand,) = body["hands"]
    np.testing.assert_allclose(hand["visibility"], torch.sigmoid(LOGITS).numpy(), atol=1e-4)
    status, body = post(server, png_bytes(), "hand.png", box="10,10,90,100", side="L")
    assert status == 200 and body["hands"][0]["box"] == [10, 10, 90, 100] and not body["hands"][0]["is_right"]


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
    assert body["frames"][0]["overlay"].startswith("data:image/jpeg;base64,")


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


def test_page_in_headless_chromium(server, tmp_path):
    sync_playwright = _playwright()
    img = tmp_path / "hand.png"
    img.write_bytes(png_bytes())
    big = tmp_path / "big.png"
    big.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 300_000)
    probs = torch.sigmoid(LOGITS).numpy()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=LAUNCH_ARGS)
        try:
            page = browser.new_page()
            page.goto(server + "/")
            page.wait_for_function("document.getElementById('detector').textContent.includes('whole image')")
            page.set_input_files("#file", str(img))
            page.wait_for_selector("#joints tbody tr", timeout=15000)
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
            browser.close()
