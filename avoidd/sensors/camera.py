"""Camera capture: one OpenCV ``VideoCapture`` read in a thread, the newest frame for the loop.

::

    async with Camera("/dev/video0", width=1920, height=1080, fps=30.0) as cam:
        frame = await cam.next_frame(timeout=1.0)   # CameraFrame: t_rx, seq, image

The monocular camera is the second sensor of the paper's fusion (Remote Sens. 2021, 13, 3364,
§2.2; Table 1: 1920×1080 at 30 fps). Its time fusion (§2.2.2) uses the camera as the slow
reference and pairs each image with the radar data of the same moment, so every frame carries
``t_rx = time.monotonic()`` taken when ``read()`` returned, on the clock the radar reader uses.

Sources (:func:`source_kind`), anything OpenCV opens:

* ``"index"``: all digits, e.g. ``"0"``, opened as the integer device index;
* ``"url"``: ``scheme://...`` (RTSP, HTTP, ...), opened with 5 s open and read timeouts so a
  dead stream is a loss, not a hang;
* ``"device"``: a path under ``/dev/`` (V4L2);
* ``"gstreamer"``: a pipeline (:func:`is_gstreamer_pipeline`), opened with ``CAP_GSTREAMER``;
* ``"file"``: an existing file, or any other string (opened as a path).

For ``"index"`` and ``"device"`` the requested ``width``, ``height`` and ``fps`` are set on the
capture; other sources decide their own format. When ``width`` and ``height`` are given, the
first frame after every (re)open is compared with them and ``camera.size_mismatch`` is logged
if it differs, because the calibrated intrinsics only hold at the calibrated resolution.

GStreamer. The PyPI OpenCV wheel has FFmpeg and V4L2 but no GStreamer; a Jetson CSI camera
needs a GStreamer pipeline (``nvarguscamerasrc ! ... ! appsink``), which JetPack's own OpenCV
supports. avoidd runs with either: :func:`check_source` (called on open) reads
``cv2.getBuildInformation()`` once and refuses a pipeline on a build without GStreamer with a
:class:`~avoidd.errors.CameraError` that says what to do, instead of a silent failure to open.

Threading. One daemon thread owns the ``VideoCapture`` from open to release (OpenCV releases
the GIL while it waits for a frame). It puts each frame in a one-frame slot under a lock and
wakes the event loop with ``loop.call_soon_threadsafe``, at most one wake-up pending at a time,
so a stalled loop holds one frame rather than a backlog of them. A frame that replaces one the
consumer has not taken is dropped and counted (:attr:`CameraStats.dropped`): a stale image is
worse than none. :meth:`Camera.next_frame` returns the frame in the slot, which is always newer
than the previous one it returned, waiting for one up to ``timeout``.

Loss and reopen. A failed read (unplugged camera, dead stream, end of a file) releases the
capture, logs ``camera.lost`` and reopens **the same source** in the thread with exponential
backoff (``reopen_min_s`` doubling to ``reopen_max_s``), logging ``camera.reopened``. Only the
first open, in ``__aenter__``, raises: a wrong source at start-up is a configuration mistake,
a loss in flight is weather. ``seq`` keeps counting across reopens.

Files. With ``loop=True`` (replay in tests and demos) a file seeks back to its first frame at
its end (or is reopened when it cannot seek) without a loss being reported. Without it, the end
of a file is a loss like any other: ``camera.lost`` (reason ``"end of file"``), then reopened
after the backoff, so the file plays again from the start. A file is read as fast as it
decodes; ``max_fps`` paces reading (``max_fps=30`` replays a 30 fps recording in real time).

Raw MJPEG. Decoding a 1920×1080 JPEG costs more CPU than anything else the fusion loop does
with a frame it does not extract (FFmpeg's decoder: ~9 ms a frame here, a quarter of a core at
30 fps), and the loop's decision (:func:`~avoidd.perception.timesync.decide`) needs only the
frame's receipt time. So with ``raw_mjpeg=True`` (the default) an MJPEG source is read
undecoded: the frame carries the JPEG bytes (:attr:`CameraFrame.jpeg`) and decodes on demand
(:attr:`CameraFrame.image`, :meth:`CameraFrame.contour_image`), in whichever thread asks,
once. This holds where OpenCV can hand over the compressed packet: the FFmpeg backend (files
such as AVI MJPG, and HTTP ``multipart/x-mixed-replace`` streams, the simulator's camera) with
``CAP_PROP_FORMAT = -1``, and the V4L2 backend with ``CAP_PROP_CONVERT_RGB = 0`` when the
device already delivers MJPG (OpenCV picks YUYV before MJPG when both are offered; the camera
is not switched). Everything else is read decoded, as before: other codecs (the FOURCC is
checked first, since FFmpeg's raw mode cannot be switched off again), GStreamer pipelines and
other backends. The first frame after every (re)open is decoded in the thread and checked — a
JPEG, of the capture's reported size, decodable by ``cv2.imdecode`` — and if it is not, raw
mode is given up for this source (``camera.raw_unavailable``): the capture is reopened decoded
at once, without a loss being counted. :attr:`CameraStats.raw` says which mode the capture is
in. A frame whose bytes later fail to decode raises :class:`FrameDecodeError` where it is
decoded (the fusion loop skips that frame).

Close. ``aclose()`` (``__aexit__``) stops the thread, waits for it without blocking the loop
(up to ``close_timeout_s``; a read stuck in a driver is left to the daemon thread, which
releases the capture when the read returns) and joins it; a second call does nothing more.
``CancelledError`` is never swallowed.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt
import structlog

from avoidd._aio import wait_for
from avoidd.config.models import CameraConfig
from avoidd.errors import CameraError

log = structlog.get_logger()

SourceKind = Literal["index", "url", "device", "gstreamer", "file"]

# Elements a pipeline commonly starts with (or is): camera and network sources, and appsink.
GSTREAMER_ELEMENTS = frozenset({
    "nvarguscamerasrc", "nvv4l2camerasrc", "v4l2src", "libcamerasrc", "videotestsrc",
    "autovideosrc", "filesrc", "rtspsrc", "udpsrc", "tcpclientsrc", "souphttpsrc", "uridecodebin",
    "urisourcebin", "playbin", "appsrc", "appsink",
})
_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")
_GSTREAMER_BUILD = re.compile(r"^\s*GStreamer:\s*(\S+)", re.MULTILINE)
_NETWORK_TIMEOUT_MS = 5000
_FPS_WINDOW = 30  # frames over which the measured rate is averaged: one second at 30 fps
# Codec tags of plain (one JPEG a frame) Motion-JPEG: AVI/V4L2 "MJPG", FFmpeg's codec name
# "mjpeg" when a stream has no tag (its first four letters), QuickTime photo-JPEG "jpeg".
MJPEG_FOURCCS = frozenset({"MJPG", "mjpe", "JPEG", "jpeg"})


class FrameDecodeError(ValueError):
    """A raw frame's JPEG bytes do not decode (a corrupt packet): that frame has no image."""


def _decode(jpeg: npt.NDArray[np.uint8], flags: int) -> npt.NDArray[np.uint8]:
    """``cv2.imdecode`` of a JPEG packet, read-only; FrameDecodeError when it yields nothing."""
    try:
        image = cv2.imdecode(jpeg, flags)
    except cv2.error as err:
        raise FrameDecodeError(f"JPEG frame does not decode: {err}") from err
    if image is None:
        raise FrameDecodeError(f"JPEG frame of {jpeg.size} bytes does not decode")
    image.setflags(write=False)
    return np.asarray(image, dtype=np.uint8)


#: The luma-only decode of each reduction :meth:`CameraFrame.contour_image` offers.
_REDUCED_LUMA: dict[int, int] = {1: cv2.IMREAD_GRAYSCALE, 2: cv2.IMREAD_REDUCED_GRAYSCALE_2,
                                 4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
                                 8: cv2.IMREAD_REDUCED_GRAYSCALE_8}


def _reduced_grey(image: npt.NDArray[np.uint8], reduction: int) -> npt.NDArray[np.uint8]:
    """The grey of a decoded image, each ``reduction``-square block averaged (read-only)."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    height, width = grey.shape[:2]
    out_w, out_h = -(-width // reduction), -(-height // reduction)
    pad_w, pad_h = out_w * reduction - width, out_h * reduction - height
    if pad_w or pad_h:
        grey = cv2.copyMakeBorder(grey, 0, pad_h, 0, pad_w, cv2.BORDER_REPLICATE)
    out = np.asarray(cv2.resize(grey, (out_w, out_h), interpolation=cv2.INTER_AREA),
                     dtype=np.uint8)
    out.setflags(write=False)
    return out


def is_jpeg(packet: npt.NDArray[np.uint8]) -> bool:
    """Whether a raw packet is a JPEG: bytes (one row) starting with the SOI marker FF D8."""
    return (packet.dtype == np.uint8 and packet.ndim <= 2 and packet.size >= 4
            and (packet.ndim == 1 or packet.shape[0] == 1)
            and int(packet.flat[0]) == 0xFF and int(packet.flat[1]) == 0xD8)


class CameraFrame:
    """One image: ``t_rx`` is ``time.monotonic()`` when it was read, ``seq`` counts the frames
    read since open (from 1, across reopens; a gap means frames were dropped).

    :attr:`image` is the read-only BGR array (H×W×3 for a colour source). A frame read raw from
    an MJPEG source (module docstring, "Raw MJPEG") holds only the JPEG bytes, :attr:`jpeg`,
    and decodes :attr:`image` the first time it is asked for, once, whichever thread asks (a
    lock makes a second asker wait for the first decode instead of repeating it): a frame
    nobody looks at costs no decoding. :attr:`decodes` counts the decodes done.
    """

    __slots__ = ("_decodes", "_greys", "_image", "_jpeg", "_lock", "_seq", "_t_rx")

    def __init__(self, t_rx: float, seq: int, image: npt.NDArray[np.uint8] | None = None, *,
                 jpeg: npt.NDArray[np.uint8] | None = None) -> None:
        if image is None and jpeg is None:
            msg = "a CameraFrame needs an image or the JPEG bytes of one"
            raise ValueError(msg)
        self._t_rx = t_rx
        self._seq = seq
        self._jpeg = jpeg
        if image is not None:
            image.setflags(write=False)
        self._image = image
        self._greys: dict[int, npt.NDArray[np.uint8]] = {}
        self._decodes = 0
        self._lock = threading.Lock()

    # Read-only, as the frozen dataclass this was: a frame is shared by threads.
    @property
    def t_rx(self) -> float:
        return self._t_rx

    @property
    def seq(self) -> int:
        return self._seq

    @property
    def jpeg(self) -> npt.NDArray[np.uint8] | None:
        """The JPEG bytes (one row) of a frame read raw, else None."""
        return self._jpeg

    @property
    def decoded(self) -> bool:
        """Whether :attr:`image` is at hand without decoding (a decoded source, or done)."""
        return self._image is not None

    @property
    def decodes(self) -> int:
        """How many times this frame's JPEG bytes were decoded (0: never looked at)."""
        return self._decodes

    @property
    def image(self) -> npt.NDArray[np.uint8]:
        """The BGR image, read-only; a raw frame decodes it now, the first time only."""
        image = self._image
        if image is not None:
            return image
        with self._lock:
            if self._image is None:
                assert self._jpeg is not None  # __init__ refuses a frame with neither
                self._decodes += 1
                self._image = _decode(self._jpeg, cv2.IMREAD_COLOR)
            return self._image

    def contour_image(self, reduction: int = 1) -> npt.NDArray[np.uint8]:
        """What contour extraction needs of this frame, at the least decoding, read-only:
        :attr:`image` when it is at hand, else the JPEG's luma, a grey H×W image; with
        ``reduction`` 2, 4 or 8 a grey image that many times smaller per side (sides rounded
        up), as :func:`avoidd.perception.projection.reduce_camera` models it.

        Extraction uses nothing of its image but the Eq. 5 grey ``0.299 R + 0.587 G + 0.114 B``
        (:func:`avoidd.perception.contour.as_grey`), and a JPEG stores exactly that grey:
        JFIF's luma is ``Y = 0.299 R + 0.587 G + 0.114 B`` of the camera's pixels, the colour
        comes as two separate chroma planes. Decoding only the luma (``IMREAD_GRAYSCALE``)
        skips the chroma's IDCT and the colour conversion, and hands extraction one plane
        instead of three equal ones; the grey differs from Eq. 5 of the decoded colour image
        only by the rounding of the colour round trip (a grey level at most). A reduction is
        libjpeg's DCT scaling (``IMREAD_REDUCED_GRAYSCALE_2``, ...): each 8×8 block's IDCT
        gives 4×4 (2×2, 1×1) pixels, the block's low frequencies — close to the mean of each
        2×2 (4×4, 8×8) block, cheaper to decode and to search. A frame decoded already gives
        its Eq. 5 grey (``cv2.cvtColor``) averaged over the same blocks (``INTER_AREA``, the
        edge replicated to a whole block). Cached per reduction like :attr:`image`; asking for
        :attr:`image` afterwards decodes the colour as well.
        """
        if reduction not in _REDUCED_LUMA:
            msg = f"reduction must be one of {tuple(_REDUCED_LUMA)}, got {reduction!r}"
            raise ValueError(msg)
        image = self._image
        if image is not None and reduction == 1:
            return image
        with self._lock:
            if self._image is not None and reduction == 1:
                return self._image
            grey = self._greys.get(reduction)
            if grey is None:
                if self._image is not None:
                    grey = _reduced_grey(self._image, reduction)
                else:
                    assert self._jpeg is not None
                    self._decodes += 1
                    grey = _decode(self._jpeg, _REDUCED_LUMA[reduction])
                self._greys[reduction] = grey
            return grey


@dataclass(frozen=True, slots=True)
class CameraStats:
    """A snapshot of a camera's counters.

    ``frames_read`` counts every frame the thread read, ``dropped`` those replaced in the slot
    before being taken, ``lost`` and ``reopened`` the losses and successful reopens, ``fps``
    the rate measured over the last 30 frames (None before two frames), ``raw`` whether the
    capture delivers JPEG bytes that frames decode on demand (module docstring, "Raw MJPEG").
    """

    frames_read: int
    dropped: int
    lost: int
    reopened: int
    fps: float | None
    raw: bool = False


def is_gstreamer_pipeline(source: str) -> bool:
    """True for a GStreamer pipeline: it contains ``!`` or starts with a known element.

    A URL is never a pipeline (``rtspsrc location=rtsp://...`` is: it starts with an element).
    """
    text = source.strip()
    if _URL.match(text):
        return False
    if "!" in text:
        return True
    first = re.split(r"[\s!]", text, maxsplit=1)[0]
    return first in GSTREAMER_ELEMENTS


def source_kind(source: str) -> SourceKind:
    """Classify a source string; see the module docstring. An existing file is a file even if
    its name looks like a pipeline (``wow!.mp4``)."""
    text = source.strip()
    if text.isdigit():
        return "index"
    if _URL.match(text):
        return "url"
    if text.startswith("/dev/"):
        return "device"
    if Path(text).is_file():
        return "file"
    if is_gstreamer_pipeline(text):
        return "gstreamer"
    return "file"


def gstreamer_in_build(build_information: str) -> bool:
    """Whether ``cv2.getBuildInformation()`` text reports GStreamer support (``YES (1.16.3)``)."""
    match = _GSTREAMER_BUILD.search(build_information)
    return match is not None and match.group(1).upper() == "YES"


@functools.cache
def gstreamer_available() -> bool:
    """Whether the imported cv2 was built with GStreamer (read once, then cached)."""
    return gstreamer_in_build(cv2.getBuildInformation())


def check_source(source: str) -> SourceKind:
    """The kind of ``source``; raises CameraError for a pipeline this cv2 cannot open."""
    kind = source_kind(source)
    if kind == "gstreamer" and not gstreamer_available():
        reason = (
            f"this is a GStreamer pipeline, but the OpenCV in use (cv2 {cv2.__version__} from "
            f"{Path(cv2.__file__).parent}) was built without GStreamer (cv2.getBuildInformation()"
            " says 'GStreamer: NO'; the PyPI opencv-python wheels never have it). Use an OpenCV "
            "with GStreamer: on a Jetson, JetPack's own (apt python3-opencv; create the venv "
            "with --system-site-packages and uninstall opencv-python-headless from it), or "
            "build OpenCV with -DWITH_GSTREAMER=ON. Or give a V4L2 device instead, e.g. "
            "/dev/video0 (a USB/UVC camera; Jetson CSI cameras need the pipeline)."
        )
        raise CameraError(source, reason)
    return kind


class Camera:
    """Reads one camera source in a thread; see the module docstring.

    ``width``, ``height`` and ``fps`` are requested from devices and checked (size only)
    against what arrives; ``loop`` replays a file source endlessly; ``max_fps`` limits the
    read rate; ``reopen_min_s`` .. ``reopen_max_s`` bound the reopen backoff;
    ``close_timeout_s`` bounds how long ``aclose()`` waits for the thread; ``raw_mjpeg=False``
    decodes every frame in the thread, as before raw reading (the benchmark's baseline).
    """

    def __init__(
        self,
        source: str | int,
        *,
        width: int | None = None,
        height: int | None = None,
        fps: float | None = None,
        loop: bool = False,
        max_fps: float | None = None,
        reopen_min_s: float = 0.1,
        reopen_max_s: float = 5.0,
        close_timeout_s: float = 5.0,
        raw_mjpeg: bool = True,
    ) -> None:
        self.source = str(source)
        self.kind = source_kind(self.source)
        if loop and self.kind != "file":
            msg = f"loop=True replays files only; {self.source!r} is a {self.kind} source"
            raise ValueError(msg)
        if max_fps is not None and not (max_fps > 0 and math.isfinite(max_fps)):
            msg = f"max_fps must be a positive number, got {max_fps!r}"
            raise ValueError(msg)
        if not 0 < reopen_min_s <= reopen_max_s or close_timeout_s <= 0:
            msg = "reopen_min_s..reopen_max_s and close_timeout_s must be positive"
            raise ValueError(msg)
        self.width = width
        self.height = height
        self.fps = fps
        self.loop = loop
        self.max_fps = max_fps
        self.raw_mjpeg = raw_mjpeg
        self._reopen_min_s = reopen_min_s
        self._reopen_max_s = reopen_max_s
        self._close_timeout_s = close_timeout_s
        # Shared with the thread: the slot and its wake-up flag under _lock; _stop is the
        # thread's only input; the counters below are written by the thread alone.
        self._lock = threading.Lock()
        self._slot: CameraFrame | None = None
        self._wake_pending = False
        self._stop = threading.Event()
        self._seq = 0
        self._dropped = 0
        self._lost = 0
        self._reopened = 0
        self._fps: float | None = None
        self._failure: CameraError | None = None
        self._raw = False  # the open capture delivers JPEG packets
        # Thread-only.
        self._cap: Any = None
        self._raw_refused = False  # raw mode failed its check on this source: never again
        self._stamps: deque[float] = deque(maxlen=_FPS_WINDOW + 1)
        # Loop-only.
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._opened: asyncio.Future[None] | None = None
        self._exited: asyncio.Future[None] | None = None
        self._ready = asyncio.Event()
        self._thread_done = False
        self._closed = False
        self._close_logged = False

    @classmethod
    def from_config(cls, config: CameraConfig, **options: Any) -> Camera:
        """A camera for the vehicle file's ``[camera]`` table; ``options`` as for ``Camera``."""
        return cls(config.source, width=config.width, height=config.height, fps=config.fps,
                   **options)

    # -- lifecycle -----------------------------------------------------------------------------

    async def __aenter__(self) -> Camera:
        await self.open()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()

    async def open(self) -> None:
        """Open the source and start the thread; CameraError when it cannot be opened."""
        if self._thread is not None:
            msg = "Camera is single-use: already opened"
            raise RuntimeError(msg)
        check_source(self.source)
        self._loop = asyncio.get_running_loop()
        self._opened = self._loop.create_future()
        self._exited = self._loop.create_future()
        self._thread = threading.Thread(target=self._run, name=f"camera {self.source}",
                                        daemon=True)
        self._thread.start()
        try:
            await self._opened
        except asyncio.CancelledError:
            self._stop.set()  # the thread releases what it opens and exits
            raise
        except CameraError:
            await self._exited  # the thread has nothing left to do: reap it
            self._thread.join()
            raise

    async def aclose(self) -> None:
        """Stop and join the thread, release the capture. Safe to call again."""
        self._closed = True
        self._ready.set()  # wake a waiting next_frame(), which now raises
        if self._thread is None or self._exited is None:
            return
        self._stop.set()
        if not self._exited.done():
            try:
                await wait_for(asyncio.shield(self._exited), self._close_timeout_s)
            except asyncio.TimeoutError:
                log.warning("camera.close_timeout", source=self.source,
                            waited_s=self._close_timeout_s)
                return
        self._thread.join()  # it has signalled its exit: this returns at once
        if not self._close_logged:
            self._close_logged = True
            log.info("camera.closed", source=self.source, frames_read=self._seq,
                     dropped=self._dropped, lost=self._lost, reopened=self._reopened)

    # -- consumer API --------------------------------------------------------------------------

    async def next_frame(self, timeout: float | None = 1.0) -> CameraFrame:
        """The newest frame not yet returned, waiting up to ``timeout`` seconds (None: forever).

        Raises ``TimeoutError`` when none arrives in time (the source may be reopening), and
        CameraError once the camera is closed or its thread failed.
        """
        if self._loop is None:
            msg = "Camera is not open: use 'async with Camera(...) as cam'"
            raise RuntimeError(msg)
        deadline = None if timeout is None else self._loop.time() + timeout
        while True:
            if self._closed:
                raise CameraError(self.source, "camera closed")
            with self._lock:  # held by the thread for a few bytecodes only
                frame, self._slot = self._slot, None
            if frame is not None:
                return frame
            if self._thread_done:
                raise self._failure or CameraError(self.source, "capture thread stopped")
            self._ready.clear()
            remaining = None if deadline is None else deadline - self._loop.time()
            late = f"camera {self.source!r}: no new frame within {timeout} s"
            if remaining is not None and remaining <= 0:
                raise TimeoutError(late)
            try:
                await wait_for(self._ready.wait(), remaining)
            except asyncio.TimeoutError:
                raise TimeoutError(late) from None

    @property
    def stats(self) -> CameraStats:
        return CameraStats(frames_read=self._seq, dropped=self._dropped, lost=self._lost,
                           reopened=self._reopened, fps=self._fps, raw=self._raw)

    # -- loop side of the hand-off ---------------------------------------------------------------

    def _to_loop(self, callback: Callable[..., None], *args: Any) -> None:
        assert self._loop is not None
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody is left to tell
            self._loop.call_soon_threadsafe(callback, *args)

    def _wake(self) -> None:
        with self._lock:
            self._wake_pending = False
        self._ready.set()

    def _resolve_open(self, error: CameraError | None) -> None:
        assert self._opened is not None
        if self._opened.done():  # open() was cancelled
            return
        if error is None:
            self._opened.set_result(None)
        else:
            self._opened.set_exception(error)

    def _on_thread_exit(self) -> None:
        assert self._exited is not None
        self._thread_done = True
        self._ready.set()
        if not self._exited.done():
            self._exited.set_result(None)

    # -- the thread ----------------------------------------------------------------------------

    def _run(self) -> None:
        try:
            try:
                self._cap = self._open_capture()
            except CameraError as err:
                self._to_loop(self._resolve_open, err)
                return
            log.info("camera.opened", source=self.source, kind=self.kind,
                     backend=self._cap.getBackendName(),
                     width=int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                     height=int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
                     fps=round(float(self._cap.get(cv2.CAP_PROP_FPS)), 3), raw=self._raw)
            self._to_loop(self._resolve_open, None)
            self._pump()
        except Exception as err:  # an OpenCV or programming error: report it, don't vanish
            log.error("camera.thread_failed", source=self.source, exc_info=err)
            self._failure = CameraError(self.source, f"capture thread failed: {err!r}")
        finally:
            self._release()
            self._to_loop(self._on_thread_exit)

    def _open_capture(self) -> Any:
        target: int | str = int(self.source) if self.kind == "index" else self.source.strip()
        api = cv2.CAP_GSTREAMER if self.kind == "gstreamer" else cv2.CAP_ANY
        params: list[int] = []
        if self.kind == "url":
            params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, _NETWORK_TIMEOUT_MS,
                      cv2.CAP_PROP_READ_TIMEOUT_MSEC, _NETWORK_TIMEOUT_MS]
        try:
            cap = cv2.VideoCapture(target, api, params)
        except cv2.error as err:
            raise CameraError(self.source, f"OpenCV failed to open it: {err}") from err
        if not cap.isOpened():
            cap.release()
            raise CameraError(self.source, self._why_not_opened())
        if self.kind in ("index", "device"):
            for prop, value in ((cv2.CAP_PROP_FRAME_WIDTH, self.width),
                                (cv2.CAP_PROP_FRAME_HEIGHT, self.height),
                                (cv2.CAP_PROP_FPS, self.fps)):
                if value is not None:
                    cap.set(prop, float(value))
        self._raw = self.raw_mjpeg and not self._raw_refused and self._enable_raw(cap)
        return cap

    @staticmethod
    def _enable_raw(cap: Any) -> bool:
        """Switch an MJPEG capture to handing over the JPEG bytes; False (and left decoding)
        for other codecs and backends. The FOURCC is checked before anything is switched,
        because FFmpeg's raw mode cannot be switched off on an open capture."""
        tag = int(cap.get(cv2.CAP_PROP_FOURCC))
        fourcc = bytes((tag >> shift) & 0xFF for shift in (0, 8, 16, 24)).decode("latin-1")
        if fourcc not in MJPEG_FOURCCS:
            return False
        backend = cap.getBackendName()
        if backend == "FFMPEG":
            return bool(cap.set(cv2.CAP_PROP_FORMAT, -1)) and cap.get(cv2.CAP_PROP_FORMAT) == -1
        if backend == "V4L2":
            return (bool(cap.set(cv2.CAP_PROP_CONVERT_RGB, 0))
                    and cap.get(cv2.CAP_PROP_CONVERT_RGB) == 0)
        return False

    def _why_not_opened(self) -> str:
        if self.kind == "file":
            if not Path(self.source.strip()).exists():
                return "cannot open: no such file"
            return "cannot open: OpenCV cannot decode this file (container or codec unsupported)"
        if self.kind in ("index", "device"):
            return ("cannot open the device: absent, busy in another process, or not readable "
                    "by this user (is it in the 'video' group?)")
        if self.kind == "url":
            return ("cannot open the stream: unreachable, refused, or a format OpenCV's FFmpeg "
                    f"backend does not read (waited up to {_NETWORK_TIMEOUT_MS / 1000:g} s)")
        return ("GStreamer could not start the pipeline; run it with gst-launch-1.0 to see "
                "why (for OpenCV it must end in appsink)")

    def _release(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def _pump(self) -> None:
        """Read until stopped; on a failed read rewind (loop=True) or reopen."""
        since_open = 0  # frames read since the last (re)open or rewind
        fresh = True  # the next frame is the first since a (re)open: check its size
        due: float | None = None  # when the next read may start, with max_fps
        while not self._stop.is_set():
            if self.max_fps is not None:
                # Pace the starts of reads, not the gaps after them, so decoding time does not
                # lower the rate; after a stall, start again from now instead of bursting.
                now = time.monotonic()
                if due is not None and due > now and self._stop.wait(due - now):
                    return
                period = 1.0 / self.max_fps
                due = now + period if due is None or due < now - period else due + period
            data, reason = self._read()
            t_rx = time.monotonic()
            if self._stop.is_set():
                return
            if data is not None:
                image = None if self._raw else data
                if fresh and self._raw:
                    image, why = self._check_raw(data)
                    if image is None:
                        if not self._decode_from_now_on(why):
                            return
                        continue  # fresh: the reopened capture's first frame is checked
                if fresh:
                    assert image is not None
                    self._check_size(image)
                    fresh = False
                since_open += 1
                self._deliver(t_rx, image, data if self._raw else None)
                continue
            if self.loop and since_open > 0 and self._rewind():
                since_open = 0
                continue
            self._lose(reason)
            if not self._reopen():
                return
            since_open = 0
            fresh = True

    def _read(self) -> tuple[npt.NDArray[np.uint8] | None, str]:
        """One frame (BGR, or the JPEG bytes in raw mode), or None and why the read failed."""
        try:
            ok, data = self._cap.read()
        except cv2.error as err:
            return None, f"read failed: {err}"
        if ok and data is not None:
            return data, ""
        reason = "end of file" if self.kind == "file" else "read failed: no frame"
        return None, reason

    def _check_raw(self, packet: npt.NDArray[np.uint8]
                   ) -> tuple[npt.NDArray[np.uint8] | None, str]:
        """The first raw packet after an open, decoded: the image when it is a JPEG of the
        capture's size, else None and why (an MJPEG flavour imdecode does not read, e.g.
        two interlaced fields a frame)."""
        if not is_jpeg(packet):
            return None, f"packet is not a JPEG ({packet.dtype} {packet.shape})"
        try:
            image = _decode(packet, cv2.IMREAD_COLOR)
        except FrameDecodeError as err:
            return None, str(err)
        width = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        got_h, got_w = image.shape[:2]
        if width > 0 and height > 0 and (got_w, got_h) != (width, height):
            return None, f"JPEG is {got_w}x{got_h}, the capture says {width}x{height}"
        return image, ""

    def _decode_from_now_on(self, why: str) -> bool:
        """Give raw mode up for this source and reopen it decoded; False when stopped before
        it could be reopened."""
        log.warning("camera.raw_unavailable", source=self.source, reason=why)
        self._raw_refused = True
        self._release()
        self._raw = False
        try:
            self._cap = self._open_capture()
        except CameraError as err:
            self._lose(f"reopen without raw mode failed: {err.reason}")
            return self._reopen()
        return True

    def _deliver(self, t_rx: float, image: npt.NDArray[np.uint8] | None,
                 jpeg: npt.NDArray[np.uint8] | None) -> None:
        self._seq += 1
        frame = CameraFrame(t_rx=t_rx, seq=self._seq, image=image, jpeg=jpeg)
        with self._lock:
            if self._slot is not None:
                self._dropped += 1
            self._slot = frame
            wake = not self._wake_pending
            self._wake_pending = True
        if wake:
            self._to_loop(self._wake)
        self._stamps.append(t_rx)
        span = self._stamps[-1] - self._stamps[0]
        if len(self._stamps) >= 2 and span > 0:
            self._fps = (len(self._stamps) - 1) / span

    def _check_size(self, image: npt.NDArray[np.uint8]) -> None:
        if self.width is None or self.height is None:
            return
        got_h, got_w = image.shape[:2]
        if (got_w, got_h) != (self.width, self.height):
            log.warning("camera.size_mismatch", source=self.source,
                        expected=f"{self.width}x{self.height}", got=f"{got_w}x{got_h}")

    def _rewind(self) -> bool:
        if self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0):
            log.debug("camera.rewound", source=self.source)
            return True
        self._release()
        try:
            self._cap = self._open_capture()
        except CameraError:
            return False
        log.debug("camera.rewound", source=self.source, reopened=True)
        return True

    def _lose(self, reason: str) -> None:
        self._release()
        self._lost += 1
        self._stamps.clear()  # the rate after a reopen is measured afresh
        log.warning("camera.lost", source=self.source, kind=self.kind, reason=reason,
                    frames_read=self._seq)

    def _reopen(self) -> bool:
        """Reopen with backoff; False when stopped first."""
        delay = self._reopen_min_s
        attempt = 0
        while not self._stop.wait(delay):
            attempt += 1
            try:
                self._cap = self._open_capture()
            except CameraError as err:
                delay = min(delay * 2, self._reopen_max_s)
                log.debug("camera.reopen_failed", source=self.source, attempt=attempt,
                          retry_in_s=delay, error=err.reason)
                continue
            self._reopened += 1
            log.info("camera.reopened", source=self.source, attempt=attempt)
            return True
        return False
