"""Video in and out: containers, image folders, masks, resampling, streaming, bad files."""

from __future__ import annotations

import tracemalloc

import av
import numpy as np
import pytest
from PIL import Image

from render.errors import OutputError, VideoError
from render.io.video import iter_frames, probe_video, read_video, write_video


def moving_square(n: int, h: int = 64, w: int = 80) -> list[np.ndarray]:
    frames = []
    for i in range(n):
        f = np.zeros((h, w, 3), np.float32)
        f[16:40, 4 + i % 40:28 + i % 40] = [0.9, 0.6, 0.2]
        frames.append(f)
    return frames


def _encode(path, frames, codec, fps=25, pix_fmt="yuv420p"):
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=fps)
        s.width, s.height, s.pix_fmt = frames[0].shape[1], frames[0].shape[0], pix_fmt
        for f in frames:
            arr = (f * 255).astype(np.uint8)
            fmt = "rgba" if arr.shape[2] == 4 else "rgb24"
            for p in s.encode(av.VideoFrame.from_ndarray(arr, format=fmt)):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def test_mp4_round_trip_is_browser_playable_h264(tmp_path):
    path = tmp_path / "a.mp4"
    assert write_video(path, moving_square(30), fps=24) == 30
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        assert s.codec_context.name == "h264" and s.codec_context.pix_fmt == "yuv420p"
        assert (s.codec_context.width, s.codec_context.height) == (80, 64)
    data = path.read_bytes()
    assert data.index(b"moov") < data.index(b"mdat")  # faststart: playable while downloading
    video = read_video(path)
    assert video.num_frames == 30 and video.fps == pytest.approx(24) and video.frames.shape[1:] == (64, 80, 3)
    np.testing.assert_allclose(video.frames[0, 28, 16], [0.9, 0.6, 0.2], atol=0.05)
    assert video.masks[0, 28, 16] == 1 and video.masks[0, 5, 5] == 0
    info = probe_video(path)
    assert info.num_frames == 30 and not info.has_alpha


def test_odd_sizes_are_padded_and_bad_frames_refused(tmp_path):
    write_video(tmp_path / "odd.mp4", [np.zeros((33, 45, 3))] * 3, fps=10)
    assert read_video(tmp_path / "odd.mp4", require_foreground=False).frames.shape[1:3] == (34, 46)
    with pytest.raises(VideoError, match="no frames"):
        write_video(tmp_path / "none.mp4", [], fps=10)
    with pytest.raises(VideoError, match="NaN"):
        write_video(tmp_path / "nan.mp4", [np.full((8, 8, 3), np.nan)], fps=10)
    assert not (tmp_path / "none.mp4").exists() and not (tmp_path / "nan.mp4").exists()
    assert not list(tmp_path.glob(".*tmp*"))  # no partial files left behind
    with pytest.raises(OutputError, match="exists"):
        write_video(tmp_path / "odd.mp4", [np.zeros((8, 8, 3))], fps=10, overwrite=False)


@pytest.mark.parametrize("suffix,codec", [(".mov", "libx264"), (".avi", "mpeg4"), (".webm", "libvpx-vp9")])
def test_other_containers_decode(tmp_path, suffix, codec):
    path = tmp_path / f"clip{suffix}"
    try:
        _encode(path, moving_square(12), codec)
    except (av.error.FFmpegError, ValueError) as exc:  # pragma: no cover - encoder availability
        pytest.skip(f"{codec} not available: {exc}")
    video = read_video(path)
    assert video.num_frames == 12 and video.frames.shape[1:] == (64, 80, 3)
    assert 400 < video.masks[0].sum() < 700  # a 24x24 square


def test_image_folder_natural_order_and_alpha_masks(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in (1, 2, 10, 3):
        rgba = np.zeros((32, 32, 4), np.uint8)
        rgba[..., :3] = 200
        rgba[4:4 + i, 4:20, 3] = 255  # alpha encodes the frame number
        rgba[0, 0, 3] = 128
        Image.fromarray(rgba).save(folder / f"frame{i}.png")
    (folder / "notes.txt").write_text("ignored")
    video = read_video(folder, folder_fps=12)
    assert video.fps == 12 and video.num_frames == 4
    assert [int(m.sum() // 16) for m in video.masks] == [1, 2, 3, 10]  # frame1, frame2, frame3, frame10
    assert video.masks[0, 0, 0] == pytest.approx(128 / 255, abs=1e-3)
    # colour is composited onto black: outside the alpha it is zero
    assert video.frames[0, 20, 25].max() == 0 and video.frames[0, 4, 4].max() == pytest.approx(200 / 255, abs=1e-3)


def test_black_background_masks_from_jpeg_folder(tmp_path):
    folder = tmp_path / "jpg"
    folder.mkdir()
    for i, f in enumerate(moving_square(3)):
        Image.fromarray((f * 255).astype(np.uint8)).save(folder / f"{i:03d}.jpg", quality=95)
    video = read_video(folder)
    # the 24x24 square, give or take the one-pixel ring that JPEG's chroma subsampling smears
    assert 24 * 24 <= video.masks[0].sum() <= 26 * 26


def test_resampling_size_and_frame_rate(tmp_path):
    path = tmp_path / "a.mp4"
    write_video(path, moving_square(40), fps=20)  # 2 s
    half = read_video(path, size=(32, 32), fps=10)
    assert half.frames.shape == (20, 32, 32, 3) and half.masks.shape == (20, 32, 32) and half.fps == 10
    # aspect kept: 80x64 -> 32x25.6, centred on black rows
    assert half.masks[:, :3].sum() == 0 and half.masks.sum() > 0
    # nearest-timestamp picks: output frame k at k/10 s shows source frame 2k
    full = read_video(path)
    np.testing.assert_array_equal(read_video(path, fps=10).frames, full.frames[::2])
    double = read_video(path, fps=40)
    assert double.num_frames == 79
    np.testing.assert_array_equal(double.frames[::2], full.frames)


def test_decoding_streams(tmp_path):
    path = tmp_path / "long.mp4"
    write_video(path, moving_square(240, 128, 128), fps=30)
    per_frame = 128 * 128 * 4 * 4  # rgb + mask, float32
    tracemalloc.start()
    count = 0
    for frame in iter_frames(path):
        count += 1
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert count == 240
    assert peak < 30 * per_frame, f"peak {peak / 1e6:.1f} MB: frames are being accumulated"
    first = next(iter_frames(path, max_frames=1))
    assert first.index == 0 and first.rgb.shape == (128, 128, 3)


@pytest.mark.parametrize("case,message", [("missing", "not found"), ("empty_folder", "no frames"),
                                          ("garbage", "cannot read"), ("suffix", "unsupported"),
                                          ("no_frames", "no video stream|no frames"),
                                          ("black", "empty foreground"),
                                          ("truncated", "")])
def test_bad_videos(tmp_path, case, message):
    path = tmp_path / "v.mp4"
    if case == "missing":
        path = tmp_path / "nothing.mp4"
    elif case == "empty_folder":
        path = tmp_path / "empty"
        path.mkdir()
    elif case == "garbage":
        path.write_bytes(b"\x00\x01garbage" * 100)
    elif case == "suffix":
        path = tmp_path / "v.xyz"
        path.write_text("x")
    elif case == "no_frames":
        with av.open(str(path), "w") as c:
            s = c.add_stream("libx264", rate=24)
            s.width = s.height = 16
            s.pix_fmt = "yuv420p"
            c.start_encoding()
    elif case == "black":
        write_video(path, [np.zeros((16, 16, 3))] * 3, fps=10)
    elif case == "truncated":
        write_video(path, moving_square(60), fps=30)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 3])
    if case == "truncated":
        # a cut-off file either decodes the frames it has or fails with a clear error, never crashes
        try:
            assert 0 < read_video(path).num_frames < 60
        except VideoError:
            pass
        return
    with pytest.raises(VideoError, match=message) as info:
        read_video(path)
    assert "\n" not in str(info.value)


def test_bad_requests(tmp_path):
    path = tmp_path / "a.mp4"
    write_video(path, moving_square(3), fps=10)
    with pytest.raises(VideoError, match="size"):
        read_video(path, size=(0, 10))
    with pytest.raises(VideoError, match="fps"):
        read_video(path, fps=-1)
    with pytest.raises(VideoError, match="more than 2 frames"):
        read_video(path, max_frames=2)
