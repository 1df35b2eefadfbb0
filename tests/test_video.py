"""Videos: tracking with stable ids, smoothing, frame skipping, resuming, broken and empty videos."""
from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest
import torch

from handvis.detectors import BoxesFileDetector, Detection
from handvis.errors import ConfigError, ImageReadError
from handvis.inference.pipeline import HandResult, HandVisibilityPipeline
from handvis.inference.tracking import HandTracker, box_iou, logit
from handvis.inference.video import VideoDecodeError, process_video, read_frames, read_jsonl
from tests.helpers import tiny_net

N_FRAMES = 16
W, H = 320, 240


class BrightnessNet(torch.nn.Module):
    """A stand-in whose logits follow the crop's brightness, so predictions change between frames."""

    def __init__(self):
        super().__init__()
        self.offset = torch.nn.Parameter(torch.linspace(-2, 2, 21))

    def forward(self, x):  # x: crops in 0..255, as a VisibilityNet takes them
        return 4 * (x / 255 - 0.45).div(0.225).mean(dim=(1, 2, 3))[:, None] + self.offset


def _hand_box(k: int, i: int) -> np.ndarray:
    """Hand k's box in frame i: the right hand moves right, the left hand moves left."""
    cx = (70 + 4 * i) if k == 0 else (250 - 4 * i)
    cy = 120 + 3 * np.sin(i / 3)
    return np.array([cx - 35, cy - 45, cx + 35, cy + 45])


def make_video(path, n=N_FRAMES, fourcc="MJPG"):
    """A video with two moving cartoon hands and a boxes file with their per-frame boxes."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10, (W, H))
    entries = {}
    rng = np.random.default_rng(0)
    for i in range(n):
        frame = np.full((H, W, 3), 30 + 40 * (i % 3), np.uint8)  # brightness changes from frame to frame
        frame += rng.integers(0, 40, frame.shape, dtype=np.uint8)  # texture: frames differ in content
        hands = []
        for k in range(2):
            b = _hand_box(k, i)
            cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
            cv2.ellipse(frame, (int(cx), int(cy + 10)), (22, 26), 0, 0, 360, (140, 172, 224), -1)
            for dx in (-18, -6, 6, 18):
                cv2.line(frame, (int(cx + dx / 2), int(cy - 10)), (int(cx + dx), int(cy - 40)), (140, 172, 224), 7)
            hands.append({"box": b.tolist(), "is_right": k == 0, "score": 0.95})
        entries[f"{path.name}#{i}"] = hands
        writer.write(frame)
    writer.release()
    boxes = path.with_suffix(".boxes.json")
    boxes.write_text(json.dumps(entries))
    return boxes


class CountingDetector(BoxesFileDetector):
    def __init__(self, path):
        super().__init__(path)
        self.calls = 0

    def __call__(self, image_rgb, name=None):
        self.calls += 1
        return super().__call__(image_rgb, name)


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    d = tmp_path_factory.mktemp("video")
    path = d / "clip.avi"
    return path, make_video(path)


def _lines(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


def test_two_moving_hands_give_two_stable_tracks_and_smoothed_visibility(clip, tmp_path):
    path, boxes = clip
    pipe = HandVisibilityPipeline(BrightnessNet(), BoxesFileDetector(boxes))
    alpha = 0.6
    summary = process_video(pipe, path, tmp_path, smoothing=alpha, progress=False)
    assert summary.complete and summary.processed == N_FRAMES and summary.reused == 0
    lines = _lines(tmp_path / "clip.jsonl")
    assert [ln["frame"] for ln in lines] == list(range(N_FRAMES))
    ids = {(h["track_id"], h["is_right"]) for ln in lines for h in ln["hands"]}
    assert len(ids) == 2 and len({i for i, _ in ids}) == 2  # two tracks, each keeps its side
    for a, b in zip(lines, lines[1:]):  # the EMA in logit space, per track
        prev = {h["track_id"]: np.array(h["visibility"]) for h in a["hands"]}
        for h in b["hands"]:
            expect = alpha * logit(prev[h["track_id"]]) + (1 - alpha) * logit(np.array(h["visibility_raw"]))
            np.testing.assert_allclose(logit(np.array(h["visibility"])), expect, atol=5e-3)  # JSON keeps 4 decimals
    # smoothing made a difference somewhere (the frames differ, so raw predictions do)
    assert any(not np.allclose(h["visibility"], h["visibility_raw"], atol=0.01) for ln in lines[1:] for h in ln["hands"])
    cap = cv2.VideoCapture(str(tmp_path / "clip.mp4"))
    n = 0
    while cap.grab():
        n += 1
    assert n == N_FRAMES and int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == W


def test_frame_skip_and_max_frames(clip, tmp_path):
    path, boxes = clip
    assert [i for i, _ in read_frames(path, frame_skip=3, max_frames=4)] == [0, 3, 6, 9]
    frame = next(read_frames(path))[1]
    assert frame.shape == (H, W, 3) and frame.dtype == np.uint8
    pipe = HandVisibilityPipeline(tiny_net(), BoxesFileDetector(boxes))
    process_video(pipe, path, tmp_path, frame_skip=5, progress=False, write_video=False)
    assert [ln["frame"] for ln in _lines(tmp_path / "clip.jsonl")] == [0, 5, 10, 15]
    with pytest.raises(ConfigError):
        list(read_frames(path, frame_skip=0))


def test_resume_skips_done_frames_and_keeps_track_ids(clip, tmp_path):
    path, boxes = clip
    full_dir, part_dir = tmp_path / "full", tmp_path / "part"
    process_video(HandVisibilityPipeline(BrightnessNet(), BoxesFileDetector(boxes)), path, full_dir,
                  smoothing=0.5, progress=False)
    det = CountingDetector(boxes)
    pipe = HandVisibilityPipeline(BrightnessNet(), det)
    process_video(pipe, path, part_dir, smoothing=0.5, max_frames=6, progress=False)
    assert det.calls == 6
    # a kill in the middle of writing frame 6 leaves a cut-off line: it must be redone
    with open(part_dir / "clip.jsonl", "a") as f:
        f.write('{"frame": 6, "hands": [{"bo')
    det.calls = 0
    summary = process_video(pipe, path, part_dir, smoothing=0.5, resume=True, progress=False)
    # the 6 stored frames are only seen again by the detector (its warm-up), not predicted
    assert det.calls == N_FRAMES - 6 + 6 and summary.reused == 6 and summary.processed == N_FRAMES - 6
    full, part = _lines(full_dir / "clip.jsonl"), _lines(part_dir / "clip.jsonl")
    assert [ln["frame"] for ln in part] == list(range(N_FRAMES))
    for a, b in zip(full, part):
        assert [h["track_id"] for h in a["hands"]] == [h["track_id"] for h in b["hands"]]
        for ha, hb in zip(a["hands"], b["hands"]):  # the smoothing state came back from the file
            np.testing.assert_allclose(ha["visibility"], hb["visibility"], atol=2e-3)
    cap = cv2.VideoCapture(str(part_dir / "clip.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == N_FRAMES  # the overlay video is whole again


class TrackingDetector(BoxesFileDetector):
    """A detector with memory, as MediaPipe's video mode: each box moves by what the frame
    before looked like."""

    def __init__(self, path):
        super().__init__(path)
        self.previous = None

    def __call__(self, image_rgb, name=None):
        shift = 0.0 if self.previous is None else float(self.previous.mean()) % 7.0
        self.previous = image_rgb
        dets = super().__call__(image_rgb, name)
        for d in dets:
            d.box = d.box + shift
        return dets


def test_a_resumed_video_matches_an_uninterrupted_run_for_a_tracking_detector(clip, tmp_path):
    path, boxes = clip
    whole, part = tmp_path / "whole", tmp_path / "part"
    process_video(HandVisibilityPipeline(BrightnessNet(), TrackingDetector(boxes)), path, whole, progress=False)
    process_video(HandVisibilityPipeline(BrightnessNet(), TrackingDetector(boxes)), path, part, max_frames=5,
                  progress=False)
    process_video(HandVisibilityPipeline(BrightnessNet(), TrackingDetector(boxes)), path, part, resume=True,
                  progress=False)  # a fresh detector, as after a kill
    a, b = _lines(whole / "clip.jsonl"), _lines(part / "clip.jsonl")
    assert [ln["frame"] for ln in b] == list(range(N_FRAMES))
    assert a == b


def test_a_resumed_run_shows_the_detector_the_last_stored_frames_only(clip, tmp_path, monkeypatch):
    import handvis.inference.video

    monkeypatch.setattr(handvis.inference.video, "WARM_UP_FRAMES", 4)
    path, boxes = clip
    det = CountingDetector(boxes)
    pipe = HandVisibilityPipeline(BrightnessNet(), det)
    process_video(pipe, path, tmp_path, max_frames=7, progress=False)
    det.calls = 0
    process_video(pipe, path, tmp_path, resume=True, progress=False)
    assert det.calls == (N_FRAMES - 7) + 4


def test_resume_with_other_settings_is_refused(clip, tmp_path):
    path, boxes = clip
    pipe = HandVisibilityPipeline(BrightnessNet(), BoxesFileDetector(boxes))
    process_video(pipe, path, tmp_path, max_frames=4, progress=False, settings={"model": "lite"}, threshold=0.5)
    before = (tmp_path / "clip.jsonl").read_text()
    for kw in ({"settings": {"model": "synth"}}, {"settings": {"model": "lite"}, "frame_skip": 2},
               {"settings": {"model": "lite"}, "threshold": 0.9}):
        with pytest.raises(ConfigError, match="would mix two runs") as exc:
            process_video(pipe, path, tmp_path, resume=True, progress=False, **kw)
        assert exc.value.field == "--resume"
        assert (tmp_path / "clip.jsonl").read_text() == before  # nothing of the stored run changed
    summary = process_video(pipe, path, tmp_path, resume=True, progress=False, settings={"model": "lite"},
                            threshold=0.5)
    assert summary.reused == 4 and summary.processed == N_FRAMES - 4


def test_a_video_cut_short_keeps_partial_results(clip, tmp_path):
    path, boxes = clip
    cut = tmp_path / "clip.avi"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    pipe = HandVisibilityPipeline(tiny_net(), BoxesFileDetector(boxes))
    with pytest.raises(VideoDecodeError, match="partial|kept") as exc:
        process_video(pipe, cut, tmp_path / "out", progress=False)
    assert "decoding stopped" in str(exc.value)
    lines = _lines(tmp_path / "out" / "clip.jsonl")
    assert 0 < len(lines) < N_FRAMES and lines[-1]["frame"] == len(lines) - 1
    assert (tmp_path / "out" / "clip.mp4").stat().st_size > 0
    assert not list((tmp_path / "out").glob(".*partial*"))


def test_empty_and_unreadable_videos(tmp_path):
    (tmp_path / "zero.mp4").write_bytes(b"")
    (tmp_path / "text.mp4").write_text("not a video")
    w = cv2.VideoWriter(str(tmp_path / "noframes.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 64))
    w.release()
    for name in ("zero.mp4", "text.mp4", "noframes.avi", "missing.mp4"):
        with pytest.raises(ImageReadError) as exc:
            list(read_frames(tmp_path / name))
        assert name in str(exc.value)


def test_frames_without_hands_are_lines_with_no_hands(clip, tmp_path):
    path, _ = clip
    pipe = HandVisibilityPipeline(tiny_net(), lambda image, name=None: [])
    summary = process_video(pipe, path, tmp_path, max_frames=3, progress=False)
    assert summary.complete
    assert [ln["hands"] for ln in _lines(tmp_path / "clip.jsonl")] == [[], [], []]


def test_predict_cli_on_videos(clip, tmp_path, model_dir, capsys):
    from handvis.cli import predict as predict_cli

    path, boxes = clip
    model = model_dir
    cut = tmp_path / "cut.avi"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    p = argparse.ArgumentParser()
    predict_cli.add_arguments(p)
    args = p.parse_args([str(path), str(cut), "--out", str(tmp_path / "out"), "--model", str(model),
                         "--boxes", str(boxes), "--max-frames", "12", "--smoothing", "0.3"])
    assert predict_cli.run(args) == 1  # the cut video failed midway
    err = capsys.readouterr().err
    assert "cut.avi" in err and "decoding stopped" in err
    assert len(_lines(tmp_path / "out" / "clip.jsonl")) == 12
    assert (tmp_path / "out" / "clip.mp4").is_file() and (tmp_path / "out" / "cut.jsonl").is_file()


# ------------------------------------------------------------------------------- tracker alone

def _hr(box, right=True, v=0.5):
    return HandResult(box=np.array(box, float), is_right=right, score=1.0, visibility=np.full(21, v))


def test_tracker_max_age_and_ids_never_reused():
    t = HandTracker(max_age=2)
    a = t.update([_hr([0, 0, 10, 10], True)])[0].track_id
    b = t.update([_hr([1, 0, 11, 10], True), _hr([100, 0, 110, 10], False)])
    assert b[0].track_id == a and b[1].track_id != a
    for _ in range(3):  # the right hand disappears for longer than max_age
        t.update([_hr([100, 0, 110, 10], False)])
    c = t.update([_hr([1, 0, 11, 10], True)])[0].track_id
    assert c not in (a, b[1].track_id)  # ids are never reused


def _two_hands_sequence(n=100, seed=0):
    """Detections of two hands crossing the frame, with what real detectors do wrong:
    a 12-frame stretch where neither is found, the left/right label flipped in 20 % of
    detections, one hand reported twice in some frames, and box jitter."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        hands = []
        if 40 <= i < 52:  # both hands lost (fast motion, blur)
            frames.append(hands)
            continue
        for k, right in ((0, True), (1, False)):
            cx = 100 + 6 * i if right else 700 - 5 * i
            cy = 300 + 40 * np.sin(i / 8 + k)
            if right and 20 <= i < 30:
                cy += 6 * (i - 20)  # a quick move
            box = np.array([cx - 40, cy - 50, cx + 40, cy + 50]) + rng.normal(0, 3, 4)
            side = right if rng.random() > 0.2 else not right
            hands.append(_hr(box, side))
            if rng.random() < 0.15:  # the same hand twice
                hands.append(_hr(box + rng.normal(0, 4, 4), right))
        frames.append(hands)
    return frames


def test_tracks_do_not_fragment_and_a_frame_never_has_two_hands_of_one_side():
    t = HandTracker()
    seen = {}
    for hands in _two_hands_sequence():
        t.update(hands)
        sides = [h.is_right for h in hands]
        assert len(sides) == len(set(sides)), sides
        for h in hands:
            seen.setdefault(h.track_id, []).append(h.is_right)
    assert len(seen) == 2, {k: len(v) for k, v in seen.items()}
    # each track keeps one side although the detector flipped the label in a fifth of the frames
    for sides in seen.values():
        assert np.mean(sides) in (0.0, 1.0) or min(np.mean(sides), 1 - np.mean(sides)) < 0.05


def test_several_people_may_show_two_right_hands():
    t = HandTracker(hands_per_side=None)
    for i in range(5):
        hands = t.update([_hr([10 + i, 0, 60 + i, 50], True), _hr([300 - i, 0, 350 - i, 50], True)])
        assert [h.is_right for h in hands] == [True, True] and len({h.track_id for h in hands}) == 2
    t = HandTracker()  # one person: the second "right" hand becomes the left one
    for i in range(5):
        hands = t.update([_hr([10 + i, 0, 60 + i, 50], True), _hr([300 - i, 0, 350 - i, 50], True)])
        assert sorted(h.is_right for h in hands) == [False, True]


def test_overlay_video_is_h264_with_pyav_and_mp4v_with_a_warning_without(clip, tmp_path, monkeypatch):
    av = pytest.importorskip("av", reason="PyAV is not installed (pip install av)")
    path, boxes = clip
    pipe = HandVisibilityPipeline(tiny_net(), BoxesFileDetector(boxes))
    summary = process_video(pipe, path, tmp_path / "h264", max_frames=4, progress=False)
    assert summary.codec == "h264"
    with av.open(str(summary.video)) as c:
        stream = c.streams.video[0]
        assert stream.codec_context.name == "h264" and stream.codec_context.pix_fmt == "yuv420p"
        assert sum(1 for _ in c.decode(stream)) == 4
    from handvis.inference import video

    monkeypatch.setattr(video, "pyav_available", lambda: False)
    with pytest.warns(UserWarning, match="pip install av"):
        summary = process_video(pipe, path, tmp_path / "mp4v", max_frames=4, progress=False)
    assert summary.codec == "mp4v"
    with av.open(str(summary.video)) as c:
        assert c.streams.video[0].codec_context.name == "mpeg4"  # MPEG-4 Part 2


def test_box_iou():
    iou = box_iou(np.array([[0, 0, 10, 10]]), np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30]]))
    np.testing.assert_allclose(iou, [[1.0, 1 / 3, 0.0]])
    with pytest.raises(ConfigError):
        HandTracker(smoothing=1.0)


def test_read_jsonl_rejects_a_foreign_file(tmp_path):
    p = tmp_path / "x.jsonl"
    p.write_text("hello\n{\"frame\": 1, \"hands\": []}\n")
    with pytest.raises(ConfigError, match="line 1"):
        read_jsonl(p)
    assert Detection([0, 0, 1, 1], True).score == 1.0
