"""H.264 colour: the encoder's keyframes and bitrate, the decoder's refusals and its
recovery after a lost picture, and a receiver that asks a camera for a keyframe over real
Zenoh. Real libx264 and FFmpeg (PyAV) on small rendered-like pictures; no timings asserted."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from common.errors import WireError
from common.keys import Keys
from common.messages import CameraInfo, ColorFrame, KeyframeRequest, encode
from common.node import Node, wait_for
from common.processes import free_port
from common.video_codec import H264Decoder, H264Encoder, to_rgb
from common.zenoh_session import ZenohConfig, open_session
from local_site.rgbd_stream import RgbdStream

H, W = 96, 128
KEYS = Keys()


def picture(i: int) -> np.ndarray:
    """A scene with edges and colour that moves 2 px a picture (so P-frames refer to the last)."""
    y, x = np.mgrid[0:H, 0:W]
    rgb = np.stack([(x * 2 + i * 4) % 256, (y * 2) % 256, ((x + y + 2 * i) % 64) * 4], axis=-1).astype(np.uint8)
    rgb[30:60, 20 + 2 * i : 50 + 2 * i] = (0, 0, 255)
    return rgb


def psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(float) - b.astype(float)) ** 2))
    return 99.0 if mse == 0 else 10 * np.log10(255**2 / mse)


def encoded(n: int, *, keyframe_at: tuple[int, ...] = ()) -> list[tuple[bytes, bool]]:
    enc = H264Encoder(W, H, fps=30, bitrate_kbps=800, keyframe_interval_s=3600)
    out = []
    for i in range(n):
        if i in keyframe_at:
            enc.request_keyframe()
        p = enc.encode(picture(i))
        out.append((p.data, p.keyframe))
    return out


def outcomes(decoder: H264Decoder, stream: list[tuple[int, bytes]]) -> list[str]:
    """'ok' or the refusal's cause for each (seq, payload)."""
    out = []
    for seq, data in stream:
        try:
            frame = decoder.decode(data, seq=seq)
            out.append("ok" if frame.height == H else "bad size")
        except WireError as exc:
            out.append(exc.cause)
    return out


def test_keyframe_at_start_on_request_and_periodically() -> None:
    assert [k for _, k in encoded(6, keyframe_at=(4,))] == [True, False, False, False, True, False]
    enc = H264Encoder(W, H, fps=30, bitrate_kbps=800, keyframe_interval_s=1e-9)  # every picture is "2 s later"
    assert all(enc.encode(picture(i)).keyframe for i in range(3))


def test_pictures_decode_in_order_and_match_the_source() -> None:
    pictures = encoded(10)
    decoder = H264Decoder((H, W))
    for i, (data, _key) in enumerate(pictures):
        assert (
            psnr_db(to_rgb(decoder.decode(data, seq=i + 1)), picture(i)) > 25
        )  # the same picture (4:2:0 costs this synthetic one ~28 dB; another picture is < 15)


def test_a_lost_picture_refuses_the_rest_until_a_keyframe_then_recovers() -> None:
    pictures = encoded(10, keyframe_at=(7,))
    stream = [(i + 1, data) for i, (data, _k) in enumerate(pictures) if i != 3]  # message 4 lost on the way
    decoder = H264Decoder((H, W))
    assert outcomes(decoder, stream) == ["ok"] * 3 + ["keyframe"] * 3 + ["ok"] * 3
    assert not decoder.needs_keyframe
    assert psnr_db(to_rgb(decoder.decode(encoded(1)[0][0], seq=11)), picture(0)) > 25  # a restarted camera, too


def test_a_receiver_that_joins_late_waits_for_a_keyframe() -> None:
    pictures = encoded(6, keyframe_at=(4,))
    assert outcomes(H264Decoder((H, W)), [(i + 1, d) for i, (d, _k) in enumerate(pictures)][2:]) == [
        "keyframe",
        "keyframe",
        "ok",
        "ok",
    ]


def _flip(data: bytes, at: list[int]) -> bytes:
    b = bytearray(data)
    for i in at:
        b[i % len(b)] ^= 0xFF
    return bytes(b)


@pytest.mark.parametrize(
    "damage, cause",
    [
        (lambda p: p[1][: len(p[1]) // 2], ("corrupt",)),  # a truncated P-frame: FFmpeg conceals; we refuse
        (lambda p: p[1] + p[2], ("h264",)),  # two access units in one message
        (lambda p: b"\x00\x00\x00\x01" + bytes(range(256)) * 4, ("h264", "keyframe")),  # garbage
        (lambda p: b"", ("h264",)),
    ],
)
def test_damaged_pictures_are_refused_with_a_cause_and_never_shown(damage, cause: tuple[str, ...]) -> None:
    pictures = [d for d, _k in encoded(3)]
    decoder = H264Decoder((H, W))
    decoder.decode(pictures[0], seq=1)
    with pytest.raises(WireError) as refused:
        decoder.decode(damage(pictures), seq=2)
    assert refused.value.cause in cause
    assert decoder.needs_keyframe  # and what follows waits for a keyframe
    assert outcomes(decoder, [(3, pictures[2])]) == ["keyframe"]


def test_a_truncated_or_corrupt_keyframe_is_refused() -> None:
    """Corruption FFmpeg can see is refused. H.264 has no checksum: some flipped bits still
    decode (to a picture of the right size; tests/unit/common/test_fuzz_decoders.py), as in PNG or zstd."""
    key = encoded(1)[0][0]
    for bad in (key[: len(key) // 3], _flip(key, list(range(200, len(key), 97)))):
        assert outcomes(H264Decoder((H, W)), [(1, bad)])[0] in ("corrupt", "h264", "keyframe")


def test_a_picture_of_another_size_is_refused_before_it_is_allocated() -> None:
    big = H264Encoder(2 * W, 2 * H, fps=30, bitrate_kbps=800).encode(np.zeros((2 * H, 2 * W, 3), np.uint8)).data
    assert outcomes(H264Decoder((H, W)), [(1, big)])[0] in ("h264", "shape")  # max_pixels, else the size check


def test_the_bitrate_can_be_lowered_between_pictures() -> None:
    rng = np.random.default_rng(0)
    enc = H264Encoder(W, H, fps=30, bitrate_kbps=2000, keyframe_interval_s=3600)

    def mean_bytes() -> float:  # noisy pictures use whatever bits they are given
        return float(
            np.mean([len(enc.encode(rng.integers(0, 256, (H, W, 3), dtype=np.uint8)).data) for _ in range(30)])
        )

    high = mean_bytes()
    assert enc.set_bitrate_kbps(200) == 200 and enc.set_bitrate_kbps(10_000) == 2000  # clamped to the top
    enc.set_bitrate_kbps(200)
    mean_bytes()  # rate control settles
    assert mean_bytes() < 0.5 * high


# --- a receiver over real Zenoh: it asks the camera for a keyframe -----------------------


@pytest.fixture()
def nodes() -> Iterator[tuple[Node, Node]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with (
        open_session(ZenohConfig(mode="router", listen=(endpoint,))),
        open_session(ZenohConfig(mode="client", connect=(endpoint,))) as a,
        open_session(ZenohConfig(mode="client", connect=(endpoint,))) as b,
        Node(a, keys=KEYS, site="remote", name="fake_camera") as camera,
        Node(b, keys=KEYS, site="local", name="receiver") as receiver,
    ):
        yield camera, receiver


def test_a_receiver_asks_for_a_keyframe_when_it_joins_and_after_a_lost_picture(nodes: tuple[Node, Node]) -> None:
    camera, receiver = nodes
    requests: list[KeyframeRequest] = []
    camera.subscribe(KEYS.camera_keyframe("main"), KeyframeRequest, requests.append)
    stream = RgbdStream(receiver, "main", idle_after_s=None)  # frames are sent a while before the first take
    info = camera.publisher(KEYS.camera_info("main"))
    color = camera.session.declare_publisher(KEYS.camera_color("main"))
    assert wait_for(lambda: color.matching_status.matching, 20.0)
    enc = H264Encoder(W, H, fps=30, bitrate_kbps=800, keyframe_interval_s=3600)
    seq = 0

    def send(i: int, *, lost: bool = False) -> None:  # a scripted camera: real encoder, the wire by hand for the loss
        nonlocal seq
        if requests:
            enc.request_keyframe()
            requests.clear()
        p, seq = enc.encode(picture(i % 20)), seq + 1
        msg = ColorFrame(
            camera="main",
            frame_index=seq,
            sim_time_s=seq / 30,
            capture_ns=seq,
            codec="h264",
            data=p.data,
            keyframe=p.keyframe,
            seq=seq,
        )
        if not lost:
            color.put(encode(msg))

    try:
        info.put(
            CameraInfo(camera="main", width=W, height=H, fx=100.0, fy=100.0, cx=63.5, cy=47.5, depth_scale_m=0.001)
        )
        assert wait_for(lambda: stream.intrinsics is not None, 10.0)
        send(0, lost=True)  # the keyframe goes before the receiver saw anything: it joins a running stream
        for i in range(1, 6):
            send(i)
        assert wait_for(lambda: stream.h264 is not None and stream.h264.keyframe_requests >= 1, 10.0)
        i = 6

        def deliver_until(got: int) -> bool:
            nonlocal i
            for _ in range(200):
                send(i)
                i += 1
                if stream.h264.decoded >= got:
                    return True
                wait_for(lambda: False, 0.01)
            return False

        assert deliver_until(3), "no picture after the keyframe request"
        assert stream.next_color(timeout_s=5.0) is not None
        refused, asked = stream.h264.refused, stream.h264.keyframe_requests
        send(i, lost=True)  # one message lost between encoder and decoder
        i += 1
        assert deliver_until(stream.h264.decoded + 3), "no recovery after the lost picture"
        assert stream.h264.refused > refused and stream.h264.keyframe_requests > asked
        frame = stream.next_color(timeout_s=5.0)
        assert frame is not None and frame.rgb.shape == (H, W, 3)
        assert receiver.rejections.counts.get(f"{KEYS.camera_color('main')}: keyframe", 0) >= 1
        assert deliver_until(stream.h264.decoded + 1)
        bare = stream.next_color(timeout_s=5.0, rgb=False)  # as the monitor takes it: it only measures
        assert bare is not None and bare.rgb is None and bare.frame_index > frame.frame_index
    finally:
        stream.close()


def test_a_stream_nobody_takes_from_stops_listening_and_rejoins_at_a_keyframe_quietly(nodes: tuple[Node, Node]) -> None:
    """An idle service costs nothing: no decode, no bytes forwarded to it. Taking again
    listens again, asks for a keyframe and skips the pictures before it without calling
    them rejections (none was lost: it was not listening)."""
    camera, receiver = nodes
    requests: list[KeyframeRequest] = []
    camera.subscribe(KEYS.camera_keyframe("main"), KeyframeRequest, requests.append)
    stream = RgbdStream(receiver, "main", idle_after_s=0.5)
    info = camera.publisher(KEYS.camera_info("main"))
    color = camera.session.declare_publisher(KEYS.camera_color("main"))
    enc = H264Encoder(W, H, fps=30, bitrate_kbps=800, keyframe_interval_s=3600)
    seq = 0

    def send() -> None:
        nonlocal seq
        if requests:
            enc.request_keyframe()
            requests.clear()
        p, seq = enc.encode(picture(seq % 20)), seq + 1
        color.put(
            encode(
                ColorFrame(
                    camera="main",
                    frame_index=seq,
                    sim_time_s=seq / 30,
                    capture_ns=seq,
                    codec="h264",
                    data=p.data,
                    keyframe=p.keyframe,
                    seq=seq,
                )
            )
        )

    def take_while_sending() -> bool:
        for _ in range(300):
            send()
            if stream.next_color(timeout_s=0.02) is not None:
                return True
        return False

    try:
        assert wait_for(lambda: color.matching_status.matching, 20.0)
        info.put(
            CameraInfo(camera="main", width=W, height=H, fx=100.0, fy=100.0, cx=63.5, cy=47.5, depth_scale_m=0.001)
        )
        assert wait_for(lambda: stream.intrinsics is not None, 10.0)
        assert take_while_sending()
        decoded = stream.h264.decoded
        for _ in range(200):  # nobody takes: the stream stops listening, the camera's publisher sees no one
            send()
            if stream.pauses and not color.matching_status.matching:
                break
            wait_for(lambda: False, 0.02)
        assert stream.pauses == 1 and not color.matching_status.matching
        paused_at = stream.h264.decoded
        assert paused_at - decoded < 200
        for _ in range(20):
            send()
        assert stream.h264.decoded == paused_at  # nothing reaches it, nothing is decoded
        asked, skipped = stream.h264.keyframe_requests, stream.h264.skipped_joining
        assert take_while_sending(), "no picture after taking again"
        # Joined mid-stream: it skipped the pictures before a keyframe and asked for one; or the
        # first picture it heard was a keyframe (x264 puts one at a scene cut, the test's
        # pictures cycle; or a late request of the first join was served) and it had no need.
        assert stream.h264.keyframe_requests > asked or stream.h264.skipped_joining == skipped, (
            stream.h264.keyframe_requests,
            asked,
            stream.h264.skipped_joining,
            skipped,
        )
        assert receiver.rejections.counts.get(f"{KEYS.camera_color('main')}: keyframe", 0) == 0
    finally:
        stream.close()
