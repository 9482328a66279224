"""H.264 colour for the wire (PyAV: FFmpeg's libx264 encoder and h264 decoder).

One message carries one access unit (one picture). The encoder is set for latency, not
compression: x264 ``ultrafast`` + ``zerolatency`` (no lookahead, no frame delay), the
baseline profile (no B-frames, so every picture can be shown as soon as it is decoded),
one thread. A keyframe (IDR, with SPS/PPS in front) starts the stream and comes again
every ``keyframe_interval_s`` or when asked (a receiver that joined or lost a frame).

The decoder never shows a torn picture. FFmpeg decodes a P-frame whose reference is
missing without complaint (it conceals), so the decoder tracks the order itself: the
messages' sequence numbers must follow on one another, and after a gap, an error, or at
the start, everything is refused until a keyframe. Each payload goes through FFmpeg's
H.264 parser first and must be exactly one access unit; the picture must come out whole
(not flagged corrupt) and of the camera's size. ``max_pixels`` stops a hostile SPS from
asking for a huge picture before anything is allocated. Every refusal is a ``WireError``
with a cause. libx264 is GPL (inside PyAV's wheels): JPEG stays available (image_codec).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from fractions import Fraction

import av
import numpy as np

from common.errors import WireError
from common.image_codec import MAX_IMAGE_PIXELS

H264_OPTIONS = {"preset": "ultrafast", "tune": "zerolatency", "profile": "baseline", "forced-idr": "1"}


@dataclass(frozen=True)
class EncodedPicture:
    data: bytes  # one access unit, Annex B
    keyframe: bool


class H264Encoder:
    """(H, W, 3) uint8 RGB pictures -> H.264 access units, one per picture, in order."""

    def __init__(
        self, width: int, height: int, *, fps: float, bitrate_kbps: int, keyframe_interval_s: float = 2.0
    ) -> None:
        if width % 2 or height % 2 or width <= 0 or height <= 0:
            raise ValueError(f"H.264 (4:2:0) needs an even, positive size, got {width}x{height}")
        if bitrate_kbps <= 0 or fps <= 0 or keyframe_interval_s <= 0:
            raise ValueError("bitrate_kbps, fps and keyframe_interval_s must be positive")
        self.width, self.height, self.keyframe_interval_s = width, height, keyframe_interval_s
        ctx = av.CodecContext.create("libx264", "w")
        ctx.width, ctx.height, ctx.pix_fmt = width, height, "yuv420p"
        # Timestamps count pictures at the camera's top rate, so x264 gives each picture
        # bitrate / fps bits whatever the rate it actually runs at: the link controller's
        # frame rate scales the bytes on the wire exactly as it does for JPEG.
        rate = Fraction(fps).limit_denominator(1000)
        ctx.time_base, ctx.framerate = 1 / rate, rate
        ctx.max_b_frames = 0
        ctx.gop_size = max(1, round(10 * keyframe_interval_s * fps))  # x264's own backstop; ours come by time
        ctx.thread_count = 1  # the camera already runs colour and depth in parallel on 2 cores
        # VBV at the top bitrate over one second: a keyframe may take a few pictures' share,
        # never seconds of it (FFmpeg's generic "maxrate"/"bufsize", fixed once open).
        self.max_bitrate_kbps = int(bitrate_kbps)
        ctx.options = {**H264_OPTIONS, "maxrate": f"{self.max_bitrate_kbps}k", "bufsize": f"{self.max_bitrate_kbps}k"}
        ctx.bit_rate = self.max_bitrate_kbps * 1000
        self._ctx = ctx
        ctx.open()
        self._pts = 0
        self._last_keyframe_s = -float("inf")
        self._keyframe_asked = True  # the first picture is a keyframe

    @property
    def bitrate_kbps(self) -> int:
        return self._ctx.bit_rate // 1000

    def set_bitrate_kbps(self, kbps: float) -> int:
        """The average bitrate from the next picture on (FFmpeg reconfigures x264 between
        pictures), within 1 kbit/s and the top bitrate it was opened with; what it applied."""
        applied = int(min(max(kbps, 1.0), self.max_bitrate_kbps))
        self._ctx.bit_rate = applied * 1000
        return applied

    def request_keyframe(self) -> None:
        self._keyframe_asked = True

    def encode(self, rgb: np.ndarray) -> EncodedPicture:
        if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.shape != (self.height, self.width, 3):
            raise ValueError(f"expected a ({self.height}, {self.width}, 3) uint8 RGB array")
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts, self._pts = self._pts, self._pts + 1
        now_s = time.monotonic()
        if self._keyframe_asked or now_s - self._last_keyframe_s >= self.keyframe_interval_s:
            frame.pict_type = av.video.frame.PictureType.I  # an IDR with forced-idr
        packets = self._ctx.encode(frame)
        if len(packets) != 1:  # zerolatency: one picture in, one access unit out
            raise RuntimeError(f"libx264 gave {len(packets)} packets for one picture")
        keyframe = packets[0].is_keyframe
        if keyframe:
            self._last_keyframe_s, self._keyframe_asked = now_s, False
        return EncodedPicture(bytes(packets[0]), keyframe)

    def close(self) -> None:
        """Flush the encoder (PyAV frees it with the object; no picture may follow)."""
        self._ctx.encode(None)


class H264Decoder:
    """H.264 access units, one per message and in order -> whole pictures, or WireError.

    ``needs_keyframe`` is True at the start and after any refusal but a keyframe wait:
    the receiver asks the camera for a keyframe then."""

    def __init__(self, expected_hw: tuple[int, int] | None = None) -> None:
        self.expected_hw = expected_hw
        self.needs_keyframe = True
        self._last_seq: int | None = None
        self._ctx = self._open()

    def _open(self) -> av.CodecContext:
        ctx = av.CodecContext.create("h264", "r")
        ctx.thread_count = 1  # frame threads would hold pictures back by a frame each
        max_pixels = MAX_IMAGE_PIXELS if self.expected_hw is None else self.expected_hw[0] * self.expected_hw[1]
        ctx.options = {"max_pixels": str(max_pixels)}
        return ctx

    def decode(self, data: bytes, *, seq: int) -> av.VideoFrame:
        """The picture in ``data`` (the message with sequence number ``seq``), as FFmpeg's
        frame (YUV; ``to_rgb`` converts): RGB is made only for the pictures someone looks at."""
        if self._last_seq is not None and seq != self._last_seq + 1:
            self._refuse_from_now()  # a lost (or dropped) message: its picture is someone's reference
        self._last_seq = seq
        if not isinstance(data, (bytes, bytearray, memoryview)) or not data:
            raise self._broken("empty or non-bytes H.264 payload", "h264")
        try:
            packets = self._ctx.parse(bytes(data)) + self._ctx.parse(None)  # None flushes: the AU is complete
        except av.FFmpegError as exc:
            raise self._broken(f"H.264 does not parse: {exc}", "h264") from exc
        if len(packets) != 1:
            raise self._broken(f"H.264 payload holds {len(packets)} access units, expected 1", "h264")
        packet = packets[0]
        if self.needs_keyframe and not packet.is_keyframe:
            raise WireError("H.264 picture refers to pictures not received: waiting for a keyframe", cause="keyframe")
        try:
            frames = self._ctx.decode(packet)
        except av.FFmpegError as exc:
            raise self._broken(f"H.264 does not decode: {exc}", "h264") from exc
        if len(frames) != 1:
            raise self._broken(f"H.264 access unit gave {len(frames)} pictures, expected 1", "h264")
        frame = frames[0]
        if frame.is_corrupt:
            raise self._broken("H.264 picture decoded with errors (concealed): not shown", "corrupt")
        hw = (frame.height, frame.width)
        if self.expected_hw is not None and hw != tuple(self.expected_hw):
            raise self._broken(f"H.264 picture is (h, w) = {hw}, expected {tuple(self.expected_hw)}", "shape")
        self.needs_keyframe = False
        return frame

    def _refuse_from_now(self) -> None:
        """Until the next keyframe, from a fresh decoder (nothing of a broken stream is kept)."""
        self.needs_keyframe = True
        self._ctx = self._open()

    def _broken(self, reason: str, cause: str) -> WireError:
        self._refuse_from_now()
        return WireError(reason, cause=cause)


def to_rgb(frame: av.VideoFrame) -> np.ndarray:
    """A decoded picture as (H, W, 3) uint8 RGB."""
    return frame.to_ndarray(format="rgb24")
