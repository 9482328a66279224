"""Video over a link that cannot carry it: the camera fits its rate, latency stays bounded.

The RGB-D stream is ~55 Mbit/s at 30 fps (the noisy depth PNG is most of it). Through a
10 Mbit/s cap most frames used to be torn by congestion drops, with the latency of a full
queue. With the local site's feedback the camera sends what fits, and colour and depth
have their own rates: the depth slows and, rather than fall below 5 fps, comes in 2x2 or
4x4 pixel blocks (a quarter or a sixteenth of the bytes), which the local site brings back
to the camera's grid; the H.264 colour (~1-2 Mbit/s) keeps its full rate (measured idle
before the blocks: ~30 fps colour beside ~3 fps depth through the cap; the order in which
depth, bitrate and colour rate give way is pinned in test_stream_rate.py).
"""

from __future__ import annotations

import time

import numpy as np

from common.impairment.profile import parse_profile
from common.keys import Keys
from common.linked_sites import linked_sites
from common.messages import DepthFrame, ServiceHealth
from common.node import Node, wait_for
from common.zenoh_session import ZenohConfig, open_session
from local_site.rgbd_stream import RgbdStream
from local_site.robot_client import RobotClient
from local_site.stream_feedback import FeedbackMeter


CAP = "to_local:rate=10mbit,latency=20ms;to_remote:latency=20ms"


def test_under_a_bandwidth_cap_the_camera_slows_down_and_latency_does_not_build_up():
    with linked_sites(impairment=parse_profile(CAP)) as sites:
        with (
            open_session(ZenohConfig(mode="client", connect=(sites.local_endpoint,))) as session,
            Node(session, keys=Keys(), site="local", name="test_viewer") as node,
        ):
            arrivals = FeedbackMeter(node, "main")
            camera: dict[str, float] = {}
            node.subscribe(node.keys.health("remote", "camera_main"), ServiceHealth, lambda h: camera.update(h.stats))
            scales: dict[int, int] = {}  # frame index -> the depth's block size
            node.subscribe(
                node.keys.camera_depth("main"), DepthFrame, lambda m: scales.__setitem__(m.frame_index, m.scale)
            )
            rgbd = RgbdStream(node, "main")
            client = RobotClient(node)
            assert wait_for(lambda: arrivals.feedback().frames > 0 and client.arm_state is not None, 90.0)
            time.sleep(8.0)  # the camera finds the link's rate
            samples, color_samples = [], []
            for _ in range(12):
                time.sleep(1.0)
                samples.append(arrivals.feedback("depth"))
                color_samples.append(arrivals.feedback("color"))
            coarse = None
            deadline = time.monotonic() + 20.0
            while coarse is None and time.monotonic() < deadline:  # a frame of blocks, as the monitor takes it
                frame = rgbd.next(timeout_s=2.0, coarse=True)
                if frame is not None and scales.get(frame.frame_index, 1) > 1:
                    coarse = frame
            # Registration, clicks and maps take only whole frames: one comes at least every 2 s.
            whole = [rgbd.next(timeout_s=6.0) for _ in range(2)]
            rgbd.close()
            rtt_ms = []
            for _ in range(9):  # small replies ride the same congested direction as the frames
                hold = client.arm_state.position_rad
                t0 = time.monotonic()
                _pid, reply = client.run_program(np.array([0.2]), hold[None, :], timeout_s=3.0)
                rtt_ms.append((time.monotonic() - t0) * 1000)
                assert reply.ok, reply.reason
    arrived_fps = [fb.frames / fb.window_s for fb in samples]
    latency_ms = np.array([fb.latency_p50_ms for fb in samples])
    lost = sum(fb.frames_lost for fb in samples) / max(1, sum(fb.frames + fb.frames_lost for fb in samples))
    # Without the feedback (measured here): ~3.7 fps arrive, 70 % of frames lost to drops, latency ~800 ms
    # and command replies ~600 ms behind the queue. With it: ~4.5 fps, 0-15 % lost while probing, ~350 ms, ~100 ms.
    # Whole frames keep coming: the colour at a useful rate, the depth at least at its floor
    # (0.5 fps; it gets what the colour leaves of the 10 Mbit/s: ~1-3 fps of ~240 KB frames).
    assert np.mean([fb.frames / fb.window_s for fb in color_samples]) >= 2.0, color_samples
    assert np.mean(arrived_fps) >= 0.5, arrived_fps
    assert lost < 0.3, [fb.frames_lost for fb in samples]  # mostly whole frames: probing loses a few, not 70 %
    # Bounded: no queue grows. 10 Mbit/s needs ~0.2 s for one frame; a full queue is ~0.8 s here.
    # The colour is what must not queue; the depth (low priority, ~0.2 s per frame on the link) only stays bounded.
    color_ms = np.array([fb.latency_p50_ms for fb in color_samples])
    assert np.median(color_ms) < 600 and color_ms[-4:].mean() < color_ms[:4].mean() + 300, color_ms
    assert np.median(latency_ms) < 1500, latency_ms
    # Replies are not stuck behind the full video backlog (~600 ms without the feedback); a
    # loaded CI machine measured medians of 100-420 ms with it, so the bound is that backlog.
    assert np.median(rtt_ms) < 600, rtt_ms
    assert camera.get("depth_rate_decreases", 0) >= 1, camera
    # A full-resolution depth (~1.9 Mbit a frame) cannot keep 5 fps beside the colour in
    # 10 Mbit/s: the depth comes in blocks instead, and a consumer still gets it on the
    # camera's grid, aligned with the colour, with readings.
    assert camera["depth_scale_changes"] >= 1 and max(scales.values()) > 1, (camera, sorted(set(scales.values())))
    assert coarse is not None, "no RGB-D frame of a coarse depth was taken"
    assert coarse.depth_m.shape == coarse.rgb.shape[:2] == (480, 640)
    assert (coarse.depth_m > 0).mean() > 0.5
    assert all(f is not None and scales[f.frame_index] == 1 for f in whole), [
        None if f is None else scales.get(f.frame_index) for f in whole
    ]
    # The depth gives way first (the order is pinned in test_stream_rate.py). On an idle host
    # the colour is never cut here; on a loaded one the CPU's delay reads as queueing and,
    # with the depth at its floor, the colour is cut too (seen at load average ~35), so its
    # exact rate is not asserted.
    assert camera["fps_target"] >= camera["depth_fps_target"], camera
    # Colour priority, in order: the depth gives way, then the H.264 bitrate, and only with
    # both at their floors the colour's rate. The colour (~1-2 Mbit/s) fits the 10 Mbit/s
    # beside the depth at a few fps, so on an idle host its rate is never cut here.
    if (
        camera["h264_bitrate_kbps"] > 300
    ):  # the colour's rate comes back before its bitrate: above the floor, it is whole
        assert camera["fps_target"] == 30, camera
