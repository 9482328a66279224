"""Colour codecs compared on real renders: ``python -m tests.bench_color_codecs``.

Renders ``--frames`` pictures of the main camera (640x480) with MuJoCo while the arm
sweeps through its joints (motion is what inter-frame coding pays for), then codes the
same sequence with JPEG (OpenCV, the camera's quality) and with H.264 (libx264 through
common.video_codec, as the camera runs it: keyframe at start and every 2 s at 30 fps) at a
few bitrates, one process, one thread. Per codec: encode and decode ms per picture
(median), mean and keyframe bytes, Mbit/s at 30 fps, PSNR of the decoded picture against
the raw render (mean and worst over the sequence). Prints a Markdown table and the load
average before and after (measurements on a shared host say little without it).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from common.image_codec import decode_color_jpeg, encode_color_jpeg  # noqa: E402
from common.video_codec import H264Decoder, H264Encoder, to_rgb  # noqa: E402
from remote_site.rendering import RgbdRenderer  # noqa: E402
from remote_site.world import load_scene  # noqa: E402

FPS = 30.0


def render_sequence(n: int, width: int = 640, height: int = 480) -> list[np.ndarray]:
    """``n`` pictures of the main camera, the arm moving ~1 rad/s per joint (at 30 fps)."""
    model = load_scene()
    data = mujoco.MjData(model)
    arm = [model.joint(f"arm_joint_{i}").qposadr[0] for i in range(1, 6)]
    out = []
    with RgbdRenderer(model, camera_name="main", width=width, height=height) as renderer:
        for i in range(n):
            t = i / FPS
            data.qpos[arm] = 0.6 * np.sin(t * np.array([1.0, 0.8, 1.2, 0.9, 1.5]))
            mujoco.mj_forward(model, data)
            rgb, _depth = renderer.render(data)
            out.append(rgb.copy())
    return out


def psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)


def bench_jpeg(seq: list[np.ndarray], quality: int) -> dict[str, float]:
    enc_ms, dec_ms, sizes, psnr = [], [], [], []
    for rgb in seq:
        t0 = time.perf_counter()
        data = encode_color_jpeg(rgb, quality)
        t1 = time.perf_counter()
        out = decode_color_jpeg(data, rgb.shape[:2])
        t2 = time.perf_counter()
        (
            enc_ms.append((t1 - t0) * 1e3),
            dec_ms.append((t2 - t1) * 1e3),
            sizes.append(len(data)),
            psnr.append(psnr_db(rgb, out)),
        )
    return _row(enc_ms, dec_ms, sizes, sizes, psnr)


def bench_h264(seq: list[np.ndarray], bitrate_kbps: int) -> dict[str, float]:
    h, w = seq[0].shape[:2]
    encoder, decoder = H264Encoder(w, h, fps=FPS, bitrate_kbps=bitrate_kbps), H264Decoder((h, w))
    enc_ms, dec_ms, sizes, key_sizes, psnr = [], [], [], [], []
    keyframe_every = round(2.0 * FPS)  # as the camera at 30 fps: every 2 s (by time there; by count here)
    for i, rgb in enumerate(seq):
        if i and i % keyframe_every == 0:
            encoder.request_keyframe()
        t0 = time.perf_counter()
        picture = encoder.encode(rgb)
        t1 = time.perf_counter()
        out = to_rgb(decoder.decode(picture.data, seq=i + 1))  # the RGB conversion counts: a consumer needs it
        t2 = time.perf_counter()
        enc_ms.append((t1 - t0) * 1e3), dec_ms.append((t2 - t1) * 1e3), sizes.append(len(picture.data))
        if picture.keyframe:
            key_sizes.append(len(picture.data))
        psnr.append(psnr_db(rgb, out))
    encoder.close()
    return _row(enc_ms, dec_ms, sizes, key_sizes, psnr)


def _row(
    enc_ms: list[float], dec_ms: list[float], sizes: list[int], key_sizes: list[int], psnr: list[float]
) -> dict[str, float]:
    return {
        "encode_ms": float(np.median(enc_ms)),
        "decode_ms": float(np.median(dec_ms)),
        "kb_mean": float(np.mean(sizes)) / 1000,
        "kb_key": float(np.mean(key_sizes)) / 1000,
        "mbit_s_30fps": float(np.mean(sizes)) * 8 * FPS / 1e6,
        "psnr_mean_db": float(np.mean(psnr)),
        "psnr_min_db": float(np.min(psnr)),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--bitrates", type=int, nargs="+", default=[1000, 2000, 4000])
    parser.add_argument("--jpeg-quality", type=int, nargs="+", default=[85])
    args = parser.parse_args(argv)
    seq = render_sequence(args.frames)
    load_before = open("/proc/loadavg").read().split()[:3]
    rows = {f"JPEG quality {q}": bench_jpeg(seq, q) for q in args.jpeg_quality}
    rows.update({f"H.264 {k} kbit/s": bench_h264(seq, k) for k in args.bitrates})
    load_after = open("/proc/loadavg").read().split()[:3]
    print(f"{args.frames} pictures 640x480 of the main camera, arm moving; 30 fps assumed for Mbit/s\n")
    print(
        "| codec | encode ms | decode ms (to RGB) | KB mean | KB keyframe | Mbit/s at 30 fps | PSNR mean / worst dB |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        print(
            f"| {name} | {r['encode_ms']:.2f} | {r['decode_ms']:.2f} | {r['kb_mean']:.1f} | {r['kb_key']:.1f} | "
            f"{r['mbit_s_30fps']:.2f} | {r['psnr_mean_db']:.1f} / {r['psnr_min_db']:.1f} |"
        )
    print(f"\nload average before / after: {' '.join(load_before)} / {' '.join(load_after)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
