"""AV1 decoding speed: our in-process decoder (rav1d, no assembly, through
`video/examples/decode_speed.rs`) against PyAV's libdav1d (ffmpeg's AV1 decoder, with its
assembly), on the same SVT-AV1 clips encoded as LeRobot encodes (crf 30, keyframe every 2
frames, preset 12), at 64×48, 192×320 and 480×640, in the same run.

    .venv-lerobot/bin/python tools/bench_av1.py [--frames 60] [--dir /tmp/av1bench]
"""

import argparse
import json
import pathlib
import subprocess
import time

import av
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent


def clip(path, h, w, n):
    x = np.arange(w)[None, :]
    y = np.arange(h)[:, None]
    rng = np.random.default_rng(0)
    with av.open(str(path), "w") as out:
        s = out.add_stream("libsvtav1", rate=10)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.options = {"crf": "30", "g": "2", "preset": "12"}
        for i in range(n):
            img = np.stack([(3 * x + 0 * y + 5 * i) % 256, (4 * y + 0 * x) % 256,
                            np.where((x + 7 * i) % 64 < 20, 230, 50) + 0 * y], -1)
            img = np.clip(img + rng.integers(-8, 9, img.shape), 0, 255).astype(np.uint8)
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(p)
        for p in s.encode():
            out.mux(p)


def pyav_speed(path, threads):
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        with av.open(str(path)) as c:
            st = c.streams.video[0]
            st.codec_context.thread_count = threads
            n = sum(1 for f in c.decode(st) if f.to_ndarray(format="rgb24") is not None)
        best = min(best, time.perf_counter() - t)
    return n / best


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--dir", type=pathlib.Path, default=pathlib.Path("/tmp/av1bench"))
    a = p.parse_args()
    a.dir.mkdir(parents=True, exist_ok=True)
    files = []
    for h, w in [(48, 64), (192, 320), (480, 640)]:
        f = a.dir / f"clip_{w}x{h}.mp4"
        clip(f, h, w, a.frames)
        files.append(f)
    out = subprocess.run(
        ["cargo", "run", "-q", "--release", "-p", "wmunit-video", "--example", "decode_speed", "--"]
        + [str(f) for f in files], cwd=ROOT, check=True, capture_output=True, text=True,
    ).stdout
    ours = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    print("| size | frames | wmunit (rav1d, 1 thread) | PyAV libdav1d, 1 thread | ratio | PyAV libdav1d, auto threads |")
    print("| --- | --- | --- | --- | --- | --- |")
    for f, o in zip(files, ours):
        one, auto = pyav_speed(f, 1), pyav_speed(f, 0)
        print(f"| {o['size']} | {o['frames']} | {o['frames_per_s']:.0f} | {one:.0f} | {o['frames_per_s'] / one:.2f} | {auto:.0f} |")


if __name__ == "__main__":
    main()
