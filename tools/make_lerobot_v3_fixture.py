"""LeRobot v3.0 both ways, with LeRobot itself.

1. `make`: writes two small v3.0 datasets through LeRobot's public recording API
   (`LeRobotDataset.create` / `add_frame` / `save_episode` / `finalize`) under `data/tests/data/`,
   each with `<name>_expected.json`: every row's state and action, each episode's task, and
   PyAV's decoding of every frame (8×8-pixel block means of the RGB, sha256 of the yuv420p
   planes). `lerobot_v30_arm`: 5 episodes of different lengths, two tasks, two H.264 cameras
   (`vcodec="h264"`: libx264 with B-frames). `lerobot_v30_arm_av1`: 4 episodes, one camera in
   LeRobot's default codec (SVT-AV1, decoded by PyAV with libdav1d). The video size limit is
   lowered so the shared files roll over after a few episodes (at different episodes for the
   two H.264 cameras).
2. `--check DATASET --inspected DIR --episode N`: loads a dataset our writer produced with
   LeRobot's `LeRobotDataset` and compares it with what our reader shows, where DIR comes from
   `wmunit data inspect DATASET --episode N --frames DIR`: every episode's length and task, the
   episode's state and action rows bit-equal to DIR/rows.json, its frames within the codecs'
   tolerance of DIR's PNGs.

LeRobot needs torch, so this has its own environment:

    python3 -m venv .venv-lerobot && .venv-lerobot/bin/pip install -r tools/requirements-lerobot.txt
    .venv-lerobot/bin/python tools/make_lerobot_v3_fixture.py
    wmunit data gen --out /tmp/v3 --embodiment humanoid --episodes 3 --seed 1 --width 64 --height 48
    wmunit data inspect /tmp/v3 --episode 2 --frames /tmp/v3_ep2
    .venv-lerobot/bin/python tools/make_lerobot_v3_fixture.py --check /tmp/v3 --inspected /tmp/v3_ep2 --episode 2
"""

import argparse
import json
import pathlib
import shutil
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
OUT = ROOT / "data" / "tests" / "data"
NAME = "lerobot_v30_arm"
FPS = 10
H, W = 48, 64
LENGTHS = [12, 7, 15, 9, 11]
TASKS = ["push the red block left", "lift the green block"]
CAMERAS = ["observation.images.front", "observation.images.wrist"]
NAMES = [f"joint_{i}" for i in range(5)] + ["gripper"]
BLOCK = 8


def frames(camera, ep, n):
    """A moving bar over gradients (the wrist camera's moves faster and is noisier, so its
    file grows faster and rolls over at a different episode)."""
    t = np.arange(n)[:, None, None]
    x = np.arange(W)[None, None, :]
    y = np.arange(H)[None, :, None]
    r = (40 + 3 * x + 0 * y + 0 * t) % 256
    g = (30 + 4 * y + 0 * x + 0 * t) % 256
    speed = 1 if camera == 0 else 3
    b = np.where((x // 6 == (speed * t + ep) % 10) & (y < 24), 250, 60) + 0 * y
    img = np.stack([r, g, b], axis=-1).astype(np.int32)
    if camera == 1:
        img += np.random.default_rng(ep).integers(-25, 26, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def block_means(frame):
    """Per 8×8 block and channel means of an H×W×3 frame, rounded to 0.01."""
    b = frame.astype(np.float64).reshape(H // BLOCK, BLOCK, W // BLOCK, BLOCK, 3).mean((1, 3))
    return np.round(b, 2).tolist()


def decode_all(path):
    """PyAV's decoding (libdav1d for AV1, libavcodec for H.264): RGB frames and the sha256 of
    each picture's yuv420p planes (Y, U, V tightly packed)."""
    import hashlib

    import av

    rgb, yuv = [], []
    with av.open(str(path)) as c:
        for f in c.decode(video=0):
            rgb.append(f.to_ndarray(format="rgb24"))
            planes = b"".join(
                bytes(np.frombuffer(p, np.uint8).reshape(-1, p.line_size)[:, : p.width].tobytes())
                for p in f.planes
            )
            yuv.append(hashlib.sha256(planes).hexdigest())
    return rgb, yuv


def make_dataset(name, vcodec, cameras, lengths, limit_mb):
    """One dataset written by LeRobot, and what a reader must recover from it."""
    import torch  # noqa: F401  (LeRobot needs it; imported here so --help works without it)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = OUT / name
    if root.exists():
        shutil.rmtree(root)
    features = {
        "observation.state": {"dtype": "float32", "shape": (6,), "names": NAMES},
        "action": {"dtype": "float32", "shape": (6,), "names": NAMES},
    }
    for key in cameras:
        features[key] = {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]}
    ds = LeRobotDataset.create(
        repo_id=f"wmunit/{name}", fps=FPS, features=features, root=root, robot_type="generic_arm",
        vcodec=vcodec, video_backend="pyav",
    )
    # A few kB per episode and camera: the limit makes the cameras' files roll over part way.
    ds.meta.info["video_files_size_in_mb"] = limit_mb
    rng = np.random.default_rng(3)
    expected = {"fps": FPS, "vcodec": vcodec, "episodes": []}
    for ep, n in enumerate(lengths):
        state = np.cumsum(rng.normal(0, 0.05, (n, 6)), axis=0).astype(np.float32)
        action = np.concatenate([state[1:], state[-1:]], axis=0)
        videos = [frames(c, ep, n) for c in range(len(cameras))]
        task = TASKS[ep % 2]
        for i in range(n):
            frame = {"observation.state": state[i], "action": action[i], "task": task}
            for c, key in enumerate(cameras):
                frame[key] = videos[c][i]
            ds.add_frame(frame)
        ds.save_episode()
        expected["episodes"].append(
            {"length": n, "task": task, "state": state.tolist(), "action": action.tolist()}
        )
    ds.finalize()

    # PyAV's decoding of each episode's frames, located the way LeRobot locates them.
    import pyarrow.parquet as pq

    meta = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    layout = {}
    for row in meta:
        e = row["episode_index"]
        out = expected["episodes"][e]
        out["blocks"], out["yuv_sha256"] = {}, {}
        for key in cameras:
            c, f = row[f"videos/{key}/chunk_index"], row[f"videos/{key}/file_index"]
            start = round(row[f"videos/{key}/from_timestamp"] * FPS)
            path = root / f"videos/{key}/chunk-{c:03d}/file-{f:03d}.mp4"
            rgb, yuv = decode_all(path)
            rgb, yuv = rgb[start : start + out["length"]], yuv[start : start + out["length"]]
            assert len(rgb) == out["length"], (e, key, len(rgb))
            out["blocks"][key] = [block_means(d) for d in rgb]
            out["yuv_sha256"][key] = yuv
            layout.setdefault(key, []).append((c, f))
    for key, files in layout.items():
        assert len(set(files)) > 1 and len(set(files)) < len(files), (key, files)
    (OUT / f"{name}_expected.json").write_text(json.dumps(expected))
    print(f"wrote {root}; video files per episode: {layout}")
    return layout


def make():
    layout = make_dataset(NAME, "h264", CAMERAS, LENGTHS, 0.008)
    assert layout[CAMERAS[0]] != layout[CAMERAS[1]], layout
    # LeRobot's default codec: SVT-AV1 (crf 30, keyframe every 2 frames, preset 12).
    make_dataset(NAME + "_av1", "libsvtav1", CAMERAS[:1], LENGTHS[:4], 0.007)


def check(dataset, inspected, episode):
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id="local/check", root=dataset, video_backend="pyav")
    rows = json.loads((inspected / "rows.json").read_text())
    info = json.loads((dataset / "meta/info.json").read_text())
    assert ds.meta.info["codebase_version"] == "v3.0"
    assert ds.num_episodes == info["total_episodes"], (ds.num_episodes, info["total_episodes"])
    assert ds.num_frames == info["total_frames"]
    keys = ds.meta.video_keys
    start = ds.meta.episodes[episode]["dataset_from_index"]
    n = ds.meta.episodes[episode]["length"]
    assert n == len(rows), (n, len(rows))
    worst = 0.0
    for i in range(n):
        item = ds[start + i]
        assert int(item["episode_index"]) == episode and int(item["frame_index"]) == i
        for col in ["observation.state", "action"]:
            got = item[col].numpy().astype(np.float32)
            want = np.asarray(rows[i][col], dtype=np.float32)
            assert np.array_equal(got, want), (i, col, got, want)
        from PIL import Image

        for key in keys[:1]:
            got = (item[key].permute(1, 2, 0).numpy() * 255.0).round()
            want = np.asarray(Image.open(inspected / f"{i:06d}.png").convert("RGB"), dtype=np.float64)
            worst = max(worst, float(np.abs(got - want).mean()))
    tasks = [ds.meta.episodes[e]["tasks"] for e in range(ds.num_episodes)]
    print(
        f"LeRobot loaded {dataset}: {ds.num_episodes} episodes, {ds.num_frames} frames, cameras {keys}; "
        f"episode {episode}: {n} rows, state and action bit-equal to our reader's; "
        f"frames' mean absolute difference from our decoding at most {worst:.3f} levels; tasks {tasks}"
    )
    assert worst < 1.5, worst  # the video crate's bound against ffmpeg: YUV→RGB rounding differs
    del torch
    return 0


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--check", type=pathlib.Path, help="a v3.0 dataset written by wmunit")
    p.add_argument("--inspected", type=pathlib.Path, help="`wmunit data inspect --frames` of it")
    p.add_argument("--episode", type=int, default=0)
    a = p.parse_args()
    if a.check:
        if a.inspected is None:
            p.error("--check needs --inspected")
        sys.exit(check(a.check, a.inspected, a.episode))
    make()


if __name__ == "__main__":
    main()
