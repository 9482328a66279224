"""Depth codecs compared on real renders: ``python -m tests.bench_depth_codecs``.

Renders the scene's main camera (640x480) and overhead camera (1280x960) with MuJoCo,
each clean and with the Kinect-like noise the camera adds, and times every lossless
candidate on the same uint16 millimetre frames, one process, one thread: encode and decode
ms (median of ``--repeat``) and bytes. Every candidate must give back the frame exactly.
Prints a Markdown table and the load average (measurements on a shared host say little
without it).
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from common.image_codec import decode_depth_png, depth_m_to_mm, encode_depth_png  # noqa: E402
from remote_site.depth_noise import DepthNoise, DepthNoiseConfig  # noqa: E402
from remote_site.rendering import RgbdRenderer  # noqa: E402
from remote_site.world import load_scene  # noqa: E402

Codec = tuple[Callable[[np.ndarray], bytes], Callable[[bytes, tuple[int, int]], np.ndarray]]


def candidates() -> dict[str, Codec]:
    import imagecodecs as ic

    def raw(shape: tuple[int, int], data: bytes) -> np.ndarray:
        return np.frombuffer(data, np.uint16).reshape(shape)

    out: dict[str, Codec] = {
        "PNG level 1, up filter (today)": (encode_depth_png, lambda b, hw: decode_depth_png(b)),
        "zstd 1, byte shuffle (blosc2)": (
            lambda d: ic.blosc2_encode(d, level=1, compressor="zstd", shuffle="shuffle", typesize=2, numthreads=1),
            lambda b, hw: raw(hw, ic.blosc2_decode(b, numthreads=1)),
        ),
        "zstd 1, delta + byte shuffle": (
            lambda d: ic.zstd_encode(ic.byteshuffle_encode(ic.delta_encode(d, axis=-1), axis=-1), level=1),
            lambda b, hw: ic.delta_decode(ic.byteshuffle_decode(raw(hw, ic.zstd_decode(b)), axis=-1), axis=-1),
        ),
        "zstd 3, delta + byte shuffle": (
            lambda d: ic.zstd_encode(ic.byteshuffle_encode(ic.delta_encode(d, axis=-1), axis=-1), level=3),
            lambda b, hw: ic.delta_decode(ic.byteshuffle_decode(raw(hw, ic.zstd_decode(b)), axis=-1), axis=-1),
        ),
        "JPEG XL lossless, effort 1": (
            lambda d: ic.jpegxl_encode(d, lossless=True, effort=1, numthreads=1),
            lambda b, hw: ic.jpegxl_decode(b, numthreads=1),
        ),
        "JPEG XL lossless, effort 2": (
            lambda d: ic.jpegxl_encode(d, lossless=True, effort=2, numthreads=1),
            lambda b, hw: ic.jpegxl_decode(b, numthreads=1),
        ),
        "LERC, max error 0.5 mm (lossless on integers)": (
            lambda d: ic.lerc_encode(d, level=0.5),
            lambda b, hw: ic.lerc_decode(b),
        ),
    }
    try:
        import rvl

        out["RVL (pip rvl)"] = (lambda d: rvl.compress(d.tobytes()), lambda b, hw: raw(hw, rvl.decompress(b)))
    except ImportError:
        pass
    return out


def frames() -> dict[str, np.ndarray]:
    model = load_scene()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    out = {}
    for camera, (w, h) in (("main", (640, 480)), ("overhead", (1280, 960))):
        with RgbdRenderer(model, camera_name=camera, width=w, height=h) as renderer:
            _rgb, depth_m = renderer.render(data)
        out[f"{w}x{h} clean"] = depth_m_to_mm(depth_m)
        out[f"{w}x{h} noisy"] = depth_m_to_mm(DepthNoise(DepthNoiseConfig(), seed=1).apply(depth_m))
    return out


def median_ms(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    return float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=15)
    args = parser.parse_args(argv)
    load_before = open("/proc/loadavg").read().split()[:3]
    rows = ["| frame | codec | KB | encode ms | decode ms |", "|---|---|---|---|---|"]
    for frame_name, depth in frames().items():
        for codec_name, (enc, dec) in candidates().items():
            blob = enc(depth)
            back = dec(blob, depth.shape)
            assert np.array_equal(np.asarray(back).reshape(depth.shape), depth), f"{codec_name} is not lossless"
            rows.append(
                f"| {frame_name} | {codec_name} | {len(blob) / 1000:.1f} | "
                f"{median_ms(lambda: enc(depth), args.repeat):.2f} | "
                f"{median_ms(lambda: dec(blob, depth.shape), args.repeat):.2f} |"
            )
    print("\n".join(rows))
    print(
        f"\nload average before / after: {' '.join(load_before)} / {' '.join(open('/proc/loadavg').read().split()[:3])}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
