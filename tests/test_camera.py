"""The camera capture thread on real video files written with cv2.VideoWriter, and its CLI."""

from __future__ import annotations

import asyncio
import itertools
import json
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from structlog.testing import capture_logs

from avoidd.cli.ctl import main as avoidctl
from avoidd.errors import CameraError
from avoidd.sensors import camera as camera_module
from avoidd.sensors.camera import (
    Camera,
    CameraFrame,
    FrameDecodeError,
    gstreamer_available,
    gstreamer_in_build,
    is_gstreamer_pipeline,
    source_kind,
)
from tests.conftest import shared_path

W, H, N = 64, 48, 10


@pytest.fixture
def video(tmp_path: Path) -> Path:
    """A 10-frame 64×48 MJPG AVI whose frame i is filled with grey level 20·i."""
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (W, H))
    assert writer.isOpened(), "this OpenCV cannot write MJPG AVI"
    for i in range(N):
        writer.write(np.full((H, W, 3), 20 * i, np.uint8))
    writer.release()
    return path


def camera_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("camera ")]


async def take(cam: Camera, count: int) -> list[CameraFrame]:
    return [await cam.next_frame(timeout=2.0) for _ in range(count)]


class TestCapture:
    @pytest.mark.asyncio
    async def test_frames_in_order(self, video: Path) -> None:
        """Frames arrive with increasing seq and monotonic stamps, as read-only BGR arrays."""
        before = time.monotonic()
        async with Camera(str(video), loop=True, max_fps=200.0) as cam:
            frames = await take(cam, 12)
        seqs = [f.seq for f in frames]
        stamps = [f.t_rx for f in frames]
        assert seqs == sorted(set(seqs))
        assert seqs[0] >= 1
        assert stamps == sorted(stamps)
        assert before <= stamps[0] <= time.monotonic()
        assert all(f.image.shape == (H, W, 3) for f in frames)
        assert not frames[0].image.flags.writeable
        with pytest.raises(AttributeError):
            frames[0].seq = 0  # type: ignore[misc]

    @pytest.mark.asyncio
    async def test_content_is_the_file(self, video: Path) -> None:
        """Frame seq n carries the file's n-th image (grey level 20·(n−1))."""
        async with Camera(str(video), max_fps=50.0) as cam:
            frames = await take(cam, 6)
        levels = [round(float(f.image.mean())) for f in frames]
        assert levels == pytest.approx([20 * (f.seq - 1) for f in frames], abs=3)

    @pytest.mark.asyncio
    async def test_slow_consumer_drops(self, video: Path) -> None:
        """A slow consumer gets the newest frame; the ones it missed are counted as dropped."""
        async with Camera(str(video), loop=True) as cam:
            taken = []
            for _ in range(5):
                taken.append(await cam.next_frame(timeout=2.0))
                await asyncio.sleep(0.02)
            stats = cam.stats
        assert stats.dropped > 0
        assert any(b.seq - a.seq > 1 for a, b in itertools.pairwise(taken))
        # Every frame read was returned, dropped, or (at most one) left in the slot.
        assert stats.frames_read - len(taken) - stats.dropped in (0, 1)
        assert stats.fps is not None
        assert stats.fps > 0

    @pytest.mark.asyncio
    async def test_close_twice_and_no_thread_left(self, video: Path) -> None:
        """aclose() twice is fine, joins the thread, and next_frame() then raises."""
        cam = Camera(str(video), loop=True)
        async with cam:
            await cam.next_frame(timeout=2.0)
            assert camera_threads()
        await cam.aclose()
        assert camera_threads() == []
        with pytest.raises(CameraError, match="closed"):
            await cam.next_frame()

    @pytest.mark.asyncio
    async def test_waiter_woken_by_close(self, video: Path) -> None:
        """A next_frame() waiting when the camera closes raises instead of hanging."""
        async with Camera(str(video), max_fps=0.5) as cam:
            await cam.next_frame(timeout=2.0)
            waiter = asyncio.create_task(cam.next_frame(timeout=None))
            await asyncio.sleep(0.01)
            await cam.aclose()
            with pytest.raises(CameraError, match="closed"):
                await asyncio.wait_for(waiter, 1.0)

    @pytest.mark.asyncio
    async def test_cancellation_propagates(self, video: Path) -> None:
        """Cancelling a task waiting for a frame cancels it; the camera still closes cleanly."""
        async with Camera(str(video), max_fps=0.5) as cam:
            await cam.next_frame(timeout=2.0)
            waiter = asyncio.create_task(cam.next_frame(timeout=None))
            await asyncio.sleep(0.01)
            waiter.cancel()
            with pytest.raises(asyncio.CancelledError):
                await waiter
            assert waiter.cancelled()
        assert camera_threads() == []

    @pytest.mark.asyncio
    async def test_timeout(self, video: Path) -> None:
        """No new frame within the timeout raises TimeoutError naming the source."""
        async with Camera(str(video), max_fps=0.5) as cam:
            await cam.next_frame(timeout=2.0)
            t0 = time.monotonic()
            with pytest.raises(TimeoutError, match=r"clip\.avi"):
                await cam.next_frame(timeout=0.1)
            assert 0.09 <= time.monotonic() - t0 < 1.0

    @pytest.mark.asyncio
    async def test_pacing(self, video: Path) -> None:
        """max_fps spaces reads by at least 1/max_fps."""
        async with Camera(str(video), max_fps=50.0) as cam:
            frames = await take(cam, 6)
        assert frames[-1].t_rx - frames[0].t_rx >= 5 / 50.0 - 0.005

    @pytest.mark.asyncio
    async def test_size_mismatch_logged(self, video: Path) -> None:
        """A source whose size differs from the configured one is reported once per open."""
        with capture_logs() as logs:
            async with Camera(str(video), width=1920, height=1080, loop=True) as cam:
                await take(cam, 3)
        mismatches = [e for e in logs if e["event"] == "camera.size_mismatch"]
        assert len(mismatches) == 1
        assert mismatches[0]["got"] == f"{W}x{H}"
        assert mismatches[0]["expected"] == "1920x1080"


def write_video(path: Path, fourcc: str) -> Path:
    """The ``video`` fixture's frames (grey level 20·i) with another codec."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*fourcc), 30.0, (W, H))
    assert writer.isOpened(), f"this OpenCV cannot write {fourcc}"
    for i in range(N):
        writer.write(np.full((H, W, 3), 20 * i, np.uint8))
    writer.release()
    return path


class TestRawMjpeg:
    @pytest.mark.asyncio
    async def test_frames_carry_jpeg_and_decode_lazily(self, video: Path) -> None:
        """An MJPG file is read raw: frames hold JPEG bytes and are not decoded until asked
        (the first after the open is, for the size check); asked twice, decoded once."""
        async with Camera(str(video), max_fps=100.0, width=W, height=H) as cam:
            frames = await take(cam, 5)
            assert cam.stats.raw
        later = [f for f in frames if f.seq > 1]
        assert later
        for f in later:
            assert f.jpeg is not None
            assert camera_module.is_jpeg(f.jpeg)
            assert not f.decoded
            assert f.decodes == 0
        f = later[0]
        image = f.image
        assert f.image is image
        assert f.decodes == 1
        assert f.decoded
        assert image.shape == (H, W, 3)
        assert not image.flags.writeable
        assert float(image.mean()) == pytest.approx(20 * (f.seq - 1), abs=3)

    @pytest.mark.asyncio
    async def test_contour_image_is_the_luma(self, video: Path) -> None:
        """contour_image() decodes the luma only, once, as one grey plane that is the Eq. 5
        grey of the colour image; a decoded frame gives its image."""
        async with Camera(str(video), max_fps=100.0) as cam:
            frames = await take(cam, 4)
        f = frames[-1]
        grey = f.contour_image()
        assert f.contour_image() is grey
        assert f.decodes == 1
        assert not f.decoded
        assert grey.shape == (H, W)
        assert grey.dtype == np.uint8
        assert not grey.flags.writeable
        colour = f.image  # asked for afterwards: the colour is decoded too
        assert f.decodes == 2
        eq5 = cv2.transform(colour, np.array([[0.114, 0.587, 0.299]], np.float32))
        assert np.abs(eq5.astype(int) - grey).max() <= 1
        assert f.contour_image() is colour

    def test_reduced_luma_is_the_block_mean(self) -> None:
        """contour_image(2) and (4) decode the luma at half and a quarter of each side (rounded
        up), once each, close to the mean of each block of the full-resolution luma."""
        rng = np.random.default_rng(3)
        u, v = np.meshgrid(np.arange(130), np.arange(97))
        image = np.clip(np.stack([u, v, u + v], axis=-1) + rng.normal(0, 2, (97, 130, 3)), 0,
                        255).astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        assert ok
        frame = CameraFrame(1.0, 1, jpeg=buf.reshape(-1))
        full = frame.contour_image().astype(np.float64)
        for r, decodes in ((2, 2), (4, 3)):
            reduced = frame.contour_image(r)
            assert frame.contour_image(r) is reduced
            assert frame.decodes == decodes
            assert reduced.shape == (-(-97 // r), -(-130 // r))
            assert not reduced.flags.writeable
            whole = full[:97 // r * r, :130 // r * r]
            mean = whole.reshape(97 // r, r, 130 // r, r).mean(axis=(1, 3))
            assert np.abs(reduced[:97 // r, :130 // r] - mean).mean() < 1.5
        assert not frame.decoded

    def test_reduced_grey_of_a_decoded_frame(self) -> None:
        """A decoded frame's reduced grey is its Eq. 5 grey averaged over whole blocks, the
        last partial block by its replicated edge; a reduction that is not 1, 2, 4, 8 is a
        ValueError."""
        rng = np.random.default_rng(4)
        image = rng.integers(0, 256, (9, 11, 3), dtype=np.uint8)
        frame = CameraFrame(1.0, 1, image)
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float64)
        reduced = frame.contour_image(2)
        assert reduced.shape == (5, 6)
        assert frame.decodes == 0
        assert reduced[0, 0] == pytest.approx(grey[0:2, 0:2].mean(), abs=0.51)
        assert reduced[4, 5] == pytest.approx(grey[8, 10], abs=0.51)  # edge, replicated
        assert reduced[4, 0] == pytest.approx(grey[8, 0:2].mean(), abs=0.51)
        with pytest.raises(ValueError, match="reduction must be one of"):
            frame.contour_image(3)

    @pytest.mark.asyncio
    @pytest.mark.parametrize("fourcc", ["mp4v", "XVID"])
    async def test_other_codecs_are_decoded(self, tmp_path: Path, fourcc: str) -> None:
        """A non-MJPEG file is read decoded as before: image at hand, no JPEG bytes."""
        path = write_video(tmp_path / f"clip-{fourcc}.avi", fourcc)
        async with Camera(str(path), max_fps=100.0) as cam:
            frames = await take(cam, 4)
            assert not cam.stats.raw
        assert all(f.decoded and f.jpeg is None and f.decodes == 0 for f in frames)
        assert all(f.image.shape == (H, W, 3) for f in frames)
        assert frames[-1].contour_image() is frames[-1].image

    @pytest.mark.asyncio
    async def test_raw_off_decodes_every_frame(self, video: Path) -> None:
        """raw_mjpeg=False: the old path, every frame decoded in the thread."""
        async with Camera(str(video), max_fps=100.0, raw_mjpeg=False) as cam:
            frames = await take(cam, 3)
            assert not cam.stats.raw
        assert all(f.decoded and f.jpeg is None for f in frames)

    @pytest.mark.asyncio
    async def test_failed_raw_check_falls_back_to_decoded(
            self, video: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        """When the first raw packet fails the check, the source is reopened decoded at once:
        logged, no loss counted, and it stays decoded across later reopens."""
        monkeypatch.setattr(camera_module, "is_jpeg", lambda packet: False)
        with capture_logs() as logs:
            async with Camera(str(video), max_fps=100.0, reopen_min_s=0.05) as cam:
                frames = await take(cam, N + 3)  # past the end of the file: lost, reopened
                stats = cam.stats
        assert not stats.raw
        assert stats.lost >= 1
        assert stats.reopened >= 1
        assert all(f.decoded and f.jpeg is None for f in frames)
        unavailable = [e for e in logs if e["event"] == "camera.raw_unavailable"]
        assert len(unavailable) == 1
        assert "not a JPEG" in unavailable[0]["reason"]
        lost = [e for e in logs if e["event"] == "camera.lost"]
        assert all(e["reason"] == "end of file" for e in lost)

    def test_corrupt_jpeg_raises_where_decoded(self) -> None:
        """Bytes that do not decode raise FrameDecodeError on access; a frame needs data."""
        frame = CameraFrame(1.0, 1, jpeg=np.frombuffer(b"\xff\xd8\xff\xe0nonsense", np.uint8))
        with pytest.raises(FrameDecodeError):
            _ = frame.image
        with pytest.raises(FrameDecodeError):
            frame.contour_image()
        with pytest.raises(ValueError, match="needs an image"):
            CameraFrame(1.0, 1)


class TestLossAndReopen:
    @pytest.mark.asyncio
    async def test_end_of_file_is_lost_and_reopened(self, video: Path) -> None:
        """Without loop, the end of a file is a loss: camera.lost, then reopened and replayed."""
        with capture_logs() as logs:
            async with Camera(str(video), reopen_min_s=0.01, max_fps=500.0) as cam:
                frames = await take(cam, N + 3)
                stats = cam.stats
        assert stats.lost >= 1
        assert stats.reopened >= 1
        assert frames[-1].seq > N  # seq keeps counting across the reopen
        lost = [e for e in logs if e["event"] == "camera.lost"]
        assert lost
        assert lost[0]["reason"] == "end of file"
        assert lost[0]["log_level"] == "warning"
        assert any(e["event"] == "camera.reopened" for e in logs)

    @pytest.mark.asyncio
    async def test_loop_rewinds_without_loss(self, video: Path) -> None:
        """With loop=True a file replays past its end with no loss reported."""
        with capture_logs() as logs:
            async with Camera(str(video), loop=True, max_fps=500.0) as cam:
                frames = await take(cam, N + 5)
                stats = cam.stats
        assert frames[-1].seq > N
        assert stats.lost == 0
        assert stats.reopened == 0
        assert not [e for e in logs if e["event"] == "camera.lost"]

    @pytest.mark.asyncio
    async def test_reopen_backs_off_while_source_is_gone(self, video: Path, tmp_path: Path) -> None:
        """A vanished source is retried with backoff and picked up again when it returns."""
        moved = tmp_path / "away.avi"
        with capture_logs() as logs:
            async with Camera(str(video), reopen_min_s=0.01, reopen_max_s=0.04) as cam:
                await cam.next_frame(timeout=2.0)
                await asyncio.to_thread(video.rename, moved)
                deadline = time.monotonic() + 2.0
                while not any(e["event"] == "camera.reopen_failed" for e in logs):
                    assert time.monotonic() < deadline, "no failed reopen attempt"
                    await asyncio.sleep(0.01)
                reopened = cam.stats.reopened
                await asyncio.to_thread(moved.rename, video)
                while cam.stats.reopened == reopened:
                    assert time.monotonic() < deadline, "not reopened"
                    await asyncio.sleep(0.01)
                await cam.next_frame(timeout=2.0)
        failed = [e for e in logs if e["event"] == "camera.reopen_failed"]
        assert failed[0]["error"] == "cannot open: no such file"
        assert all(e["retry_in_s"] <= 0.04 for e in failed)


class TestSources:
    @pytest.mark.asyncio
    async def test_unopenable_source(self, tmp_path: Path) -> None:
        """A source that cannot be opened raises CameraError carrying it; no thread stays."""
        missing = str(tmp_path / "nothing.avi")
        with pytest.raises(CameraError, match="no such file") as info:
            async with Camera(missing):
                pass
        assert info.value.source == missing
        assert missing in str(info.value)
        assert camera_threads() == []

    @pytest.mark.asyncio
    async def test_undecodable_file(self, tmp_path: Path) -> None:
        """A file OpenCV cannot decode is refused at open with that reason."""
        junk = tmp_path / "junk.avi"
        junk.write_bytes(b"not a video at all" * 10)
        with pytest.raises(CameraError, match="cannot decode"):
            async with Camera(str(junk)):
                pass

    @pytest.mark.parametrize("source", [
        "nvarguscamerasrc sensor-id=0 ! video/x-raw(memory:NVMM),width=1920,height=1080 ! "
        "nvvidconv ! video/x-raw,format=BGRx ! videoconvert ! appsink drop=true",
        "v4l2src device=/dev/video0 ! videoconvert ! appsink",
        "videotestsrc ! appsink",
        "rtspsrc location=rtsp://10.0.0.2/stream latency=0 ! decodebin ! appsink",
        "  appsink",
        "nvarguscamerasrc",
    ])
    def test_pipelines_detected(self, source: str) -> None:
        """Strings with '!' or starting with a known element are GStreamer pipelines."""
        assert is_gstreamer_pipeline(source)
        assert source_kind(source) == "gstreamer"

    @pytest.mark.parametrize(("source", "kind"), [
        ("0", "index"), (" 2 ", "index"), ("/dev/video0", "device"),
        ("rtsp://10.0.0.2:8554/cam", "url"), ("http://host/x?a=!b", "url"),
        ("flight.mp4", "file"), ("v4l2src.mp4", "file"),
    ])
    def test_other_sources(self, source: str, kind: str) -> None:
        """Indices, devices, URLs (even with '!') and file names are not pipelines."""
        assert not is_gstreamer_pipeline(source)
        assert source_kind(source) == kind

    def test_existing_file_with_bang_is_a_file(self, tmp_path: Path) -> None:
        """An existing file is a file even when its name contains '!'."""
        path = tmp_path / "wow!.avi"
        path.write_bytes(b"")
        assert source_kind(str(path)) == "file"

    def test_build_information_parsed(self) -> None:
        """The GStreamer line of cv2.getBuildInformation() decides support."""
        assert gstreamer_in_build("  Video I/O:\n    GStreamer:                   YES (1.16.3)\n")
        assert not gstreamer_in_build("  Video I/O:\n    GStreamer:                   NO\n")
        assert not gstreamer_in_build("no such line")

    @pytest.mark.asyncio
    async def test_pipeline_without_gstreamer_fails_at_start(self) -> None:
        """A pipeline on a cv2 without GStreamer fails at open, saying why and what to do."""
        if gstreamer_available():
            pytest.skip("this OpenCV has GStreamer")
        with pytest.raises(CameraError) as info:
            async with Camera("videotestsrc ! appsink"):
                pass
        message = str(info.value)
        assert "GStreamer" in message
        assert "JetPack" in message
        assert "/dev/video0" in message
        assert camera_threads() == []

    def test_loop_only_for_files(self) -> None:
        """loop=True on a live source is a caller mistake."""
        with pytest.raises(ValueError, match="files only"):
            Camera("0", loop=True)

    @pytest.mark.data
    @pytest.mark.asyncio
    async def test_real_video(self) -> None:
        """The shared wooden-pole clip opens and gives 2560×1440 colour frames."""
        path = shared_path("video", "wooden_pole_closeup_sample_1.mp4")
        async with Camera(str(path), width=2560, height=1440) as cam:
            frames = await take(cam, 2)
        assert all(f.image.shape == (1440, 2560, 3) for f in frames)
        assert frames[1].seq > frames[0].seq


class TestCli:
    def test_json_report(self, video: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """--frames 5 --json reports the resolution, the frames and a measured rate."""
        assert avoidctl(["camera", "--source", str(video), "--frames", "5", "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        assert (report["width"], report["height"], report["channels"]) == (W, H, 3)
        assert report["frames"] == 5
        assert report["kind"] == "file"
        assert report["frames_read"] >= 5
        assert report["dropped"] >= 0
        assert report["fps"] is not None
        assert report["fps"] > 0

    def test_snapshot_and_text(self, video: Path, tmp_path: Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
        """--snapshot writes the last frame; the text report gives the resolution."""
        out = tmp_path / "snap.png"
        assert avoidctl(["camera", "--source", str(video), "--frames", "3",
                         "--snapshot", str(out)]) == 0
        assert f"{W}x{H}" in capsys.readouterr().out
        image = cv2.imread(str(out))
        assert image is not None
        assert image.shape == (H, W, 3)

    def test_duration(self, video: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """--duration stops after about that long."""
        t0 = time.monotonic()
        assert avoidctl(["camera", "--source", str(video), "--duration", "0.2", "--json"]) == 0
        assert 0.2 <= time.monotonic() - t0 < 2.0
        assert json.loads(capsys.readouterr().out)["frames"] >= 1

    def test_unopenable_exits_1(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """A source that cannot be opened exits 1 with the reason on stderr."""
        missing = str(tmp_path / "nothing.avi")
        assert avoidctl(["camera", "--source", missing]) == 1
        err = capsys.readouterr().err
        assert missing in err
        assert "no such file" in err

    def test_pipeline_without_gstreamer_exits_1(self, capsys: pytest.CaptureFixture[str]) -> None:
        """The GStreamer explanation reaches the operator."""
        if gstreamer_available():
            pytest.skip("this OpenCV has GStreamer")
        assert avoidctl(["camera", "--source", "videotestsrc ! appsink"]) == 1
        assert "without GStreamer" in capsys.readouterr().err

    @pytest.mark.parametrize("argv", [
        ["--frames", "5", "--duration", "1"], ["--frames", "0"], ["--snapshot", "x.unknown"],
    ])
    def test_usage_exits_2(self, video: Path, argv: list[str],
                           capsys: pytest.CaptureFixture[str]) -> None:
        """Conflicting or invalid options are usage errors."""
        try:
            code = avoidctl(["camera", "--source", str(video), *argv])
        except SystemExit as exit_:
            code = int(exit_.code or 0)
        assert code == 2
        assert capsys.readouterr().err
