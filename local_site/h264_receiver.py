"""One camera's H.264 colour at the local site: every picture decoded, in order, once.

An H.264 picture may refer to the ones before it, so unlike a JPEG it cannot be decoded
only when someone wants it: each message is decoded as it arrives, on a thread of this
receiver's own (Zenoh's callback thread only queues it), and handed on as FFmpeg's frame
(YUV; RGB is made only for the pictures a consumer takes). A message the decoder refuses
(a gap in the publisher's sequence numbers: a lost frame, or one dropped here because the
queue was full; a corrupt or hostile payload; a picture waiting for its keyframe) is
counted as a rejection on the colour key with its cause and never handed on; whenever the
decoder waits for a keyframe, the camera is asked for one (at most every
``KEYFRAME_REQUEST_PERIOD_S``). At the start (and on ``rejoin``, after its owner stopped
listening for a while) the decoder waits for a keyframe too: a receiver that joins a
running stream asks at its first picture, and skips the pictures before the keyframe
quietly (``skipped_joining``: nothing was lost, it was not listening).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

import av

from common.errors import WireError
from common.messages import ColorFrame, KeyframeRequest
from common.node import Node
from common.video_codec import H264Decoder

QUEUE_FRAMES = 8  # waiting to be decoded; beyond, the oldest is dropped (and a keyframe asked for)
KEYFRAME_REQUEST_PERIOD_S = 0.5


class H264Receiver:
    def __init__(self, node: Node, camera: str, on_picture: Callable[[ColorFrame, av.VideoFrame, int], None]) -> None:
        """``on_picture(msg, picture, arrival_ns)`` runs on this receiver's thread for each
        picture decoded whole (``arrival_ns``: wall clock when ``put`` got it)."""
        self.node, self.camera, self._on_picture = node, camera, on_picture
        self.key = node.keys.camera_color(camera)
        self._keyframe_out = node.publisher(node.keys.camera_keyframe(camera))
        self._decoder = H264Decoder()  # the size is checked by the consumer against CameraInfo
        self._queue: deque[tuple[ColorFrame, int]] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._last_request_s = -float("inf")
        self.decoded = self.refused = self.dropped = self.keyframe_requests = self.skipped_joining = 0
        self._joining = True
        self._thread = threading.Thread(target=self._run, name=f"h264-{camera}", daemon=True)
        self._thread.start()

    def put(self, msg: ColorFrame) -> None:
        """Queue one message for decoding (any thread; returns at once)."""
        with self._cond:
            if len(self._queue) >= QUEUE_FRAMES:
                self._queue.popleft()  # its gap in the sequence makes the decoder wait for a keyframe
                self.dropped += 1
            self._queue.append((msg, time.time_ns()))
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                msg, arrival_ns = self._queue.popleft()
                joining = self._joining = self._joining and not msg.keyframe
            if joining:
                self.skipped_joining += 1
                self._ask_keyframe("joining the stream")
                continue
            try:
                picture = self._decoder.decode(msg.data, seq=msg.seq)
            except WireError as exc:
                self.refused += 1
                self.node.rejections.add(self.key, exc)
                if self._decoder.needs_keyframe:
                    self._ask_keyframe(str(exc))
                continue
            except Exception as exc:  # a decoder bug the fuzzing missed: this thread must outlive it
                self.refused += 1
                self.node.rejections.add(self.key, f"H.264 decoder failed: {type(exc).__name__}: {exc}", "decoder")
                self._decoder = H264Decoder()
                self._joining = True
                continue
            self.decoded += 1
            self._on_picture(msg, picture, arrival_ns)

    def rejoin(self) -> None:
        """The owner listens again after a pause: start over from the next keyframe."""
        with self._cond:
            self._queue.clear()
            self._decoder = H264Decoder()
            self._joining = True

    def _ask_keyframe(self, reason: str) -> None:
        now_s = time.monotonic()
        if now_s - self._last_request_s < KEYFRAME_REQUEST_PERIOD_S:
            return
        self._last_request_s = now_s
        self.keyframe_requests += 1
        self._keyframe_out.put(KeyframeRequest(camera=self.camera, reason=reason[:256]))

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout=1.0)
