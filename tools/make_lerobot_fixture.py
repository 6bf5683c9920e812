"""Writes a small LeRobot v2.1 dataset the way LeRobot 0.3.x does, plus the values our reader
must recover from it, and checks datasets our writer produced with the same Python stack.

LeRobot writes each episode table with HF `datasets` (`Dataset.from_dict(..., features)`
then `.to_parquet`), vectors as `Sequence(length=n, Value("float32"))` (arrow
`fixed_size_list<float>[n]`), scalars as `Value`, and per-episode statistics with numpy
(`min/max/mean/std` over frames, `count`; images in [0, 1] as `[3, 1, 1]`). This script follows
that recipe with the `datasets` library itself, so the fixture is what a real LeRobot dataset
looks like on disk without installing torch.

    python3 -m venv .venv && .venv/bin/pip install -r tools/requirements-data.txt
    .venv/bin/python tools/make_lerobot_fixture.py            # writes data/tests/data/
    .venv/bin/python tools/make_lerobot_fixture.py --check DIR  # reads one of our datasets

The fixture is a GR1-like humanoid (29 joints) with GR00T's `meta/modality.json` giving the
keys in a different order from the registry's, and one H.264 and one AV1 camera.
"""

import argparse
import json
import pathlib
import shutil

import av
import datasets
import numpy as np
import pyarrow.parquet as pq

ROOT = pathlib.Path(__file__).resolve().parent.parent
OUT = ROOT / "data" / "tests" / "data"
FPS = 15
H, W = 48, 64
# Keys in file order (GR00T datasets are sliced by modality.json, not by the registry's order).
STATE_KEYS = [("left_arm", 7), ("left_hand", 6), ("right_arm", 7), ("right_hand", 6), ("waist", 3)]


def frames(ep, n):
    t = np.arange(n)[:, None, None]
    x = np.arange(W)[None, None, :]
    y = np.arange(H)[None, :, None]
    r = (40 + 3 * x + 0 * y + 0 * t) % 256
    g = (30 + 4 * y + 0 * x + 0 * t) % 256
    b = np.where((x // 6 == (t + ep) % 10) & (y < 24), 250, 60) + 0 * y
    return np.stack([r, g, b], axis=-1).astype(np.uint8)


def encode(path, video, codec):
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        s = out.add_stream(codec, rate=FPS)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        if codec == "libx264":
            s.options = {"crf": "18", "g": "2"}
        else:
            s.options = {"crf": "30", "g": "2", "preset": "12"}
        for f in video:
            for p in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                out.mux(p)
        for p in s.encode():
            out.mux(p)


def decode(path):
    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


def vec_stats(x):
    return {
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "count": [len(x)],
    }


def img_stats(v):
    x = v.astype(np.float64) / 255.0
    k = lambda a: a.reshape(3, 1, 1).tolist()
    return {
        "min": k(x.min((0, 1, 2))),
        "max": k(x.max((0, 1, 2))),
        "mean": k(x.mean((0, 1, 2))),
        "std": k(x.std((0, 1, 2))),
        "count": [len(v)],
    }


def make():
    root = OUT / "lerobot_v21_gr1"
    if root.exists():
        shutil.rmtree(root)
    (root / "meta").mkdir(parents=True)
    dim = sum(d for _, d in STATE_KEYS)
    names = [f"{k}_{i}" for k, d in STATE_KEYS for i in range(d)]
    cams = {"observation.images.ego_view": "libx264", "observation.images.side_av1": "libsvtav1"}
    features = {
        "observation.state": {"dtype": "float32", "shape": [dim], "names": names},
        "action": {"dtype": "float32", "shape": [dim], "names": names},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    for key, codec in cams.items():
        features[key] = {
            "dtype": "video",
            "shape": [H, W, 3],
            "names": ["height", "width", "channels"],
            "info": {"video.fps": float(FPS), "video.height": H, "video.width": W, "video.channels": 3,
                     "video.codec": "h264" if codec == "libx264" else "av1", "video.pix_fmt": "yuv420p",
                     "video.is_depth_map": False, "has_audio": False},
        }
    hf = datasets.Features({
        "observation.state": datasets.Sequence(length=dim, feature=datasets.Value("float32")),
        "action": datasets.Sequence(length=dim, feature=datasets.Value("float32")),
        "timestamp": datasets.Value("float32"),
        "frame_index": datasets.Value("int64"),
        "episode_index": datasets.Value("int64"),
        "index": datasets.Value("int64"),
        "task_index": datasets.Value("int64"),
    })
    rng = np.random.default_rng(0)
    tasks = ["pick up the apple", "open the drawer"]
    lengths = [21, 14]
    episodes, ep_stats, expected, index = [], [], {"episodes": []}, 0
    for ep, n in enumerate(lengths):
        state = rng.normal(size=(n, dim)).astype(np.float32)
        action = (state + 0.1 * rng.normal(size=(n, dim))).astype(np.float32)
        ts = (np.arange(n) / FPS).astype(np.float32)
        d = {
            "observation.state": state, "action": action, "timestamp": ts,
            "frame_index": np.arange(n), "episode_index": np.full(n, ep), "index": index + np.arange(n),
            "task_index": np.full(n, ep % 2),
        }
        path = root / f"data/chunk-000/episode_{ep:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        datasets.Dataset.from_dict(d, features=hf, split="train").to_parquet(str(path))
        stats = {"observation.state": vec_stats(state.astype(np.float64)), "action": vec_stats(action.astype(np.float64))}
        decoded_means = {}
        for key, codec in cams.items():
            video = frames(ep, n)
            vp = root / f"videos/chunk-000/{key}/episode_{ep:06d}.mp4"
            encode(vp, video, codec)
            stats[key] = img_stats(video)
            decoded_means[key] = decode(vp).reshape(n, -1).mean(1).tolist()
        for k in ["timestamp", "frame_index", "episode_index", "index", "task_index"]:
            stats[k] = vec_stats(np.asarray(d[k], dtype=np.float64)[:, None])
        episodes.append({"episode_index": ep, "tasks": [tasks[ep % 2]], "length": n})
        ep_stats.append({"episode_index": ep, "stats": stats})
        expected["episodes"].append({
            "length": n,
            "state_row_3": state[3].tolist(),
            "action_last": action[-1].tolist(),
            "timestamp_last": float(ts[-1]),
            "frame_means": decoded_means,
        })
        index += n
    info = {
        "codebase_version": "v2.1", "robot_type": "GR1ArmsAndWaistFourierHands", "total_episodes": len(lengths),
        "total_frames": index, "total_tasks": 2, "total_videos": 2 * len(lengths), "total_chunks": 1,
        "chunks_size": 1000, "fps": FPS, "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": features,
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    (root / "meta/episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
    (root / "meta/tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(tasks)))
    (root / "meta/episodes_stats.jsonl").write_text("".join(json.dumps(e) + "\n" for e in ep_stats))
    modality, at = {"state": {}, "action": {}}, 0
    for k, dk in STATE_KEYS:
        modality["state"][k] = {"start": at, "end": at + dk}
        modality["action"][k] = {"start": at, "end": at + dk}
        at += dk
    (root / "meta/modality.json").write_text(json.dumps(modality, indent=4))
    # LeRobot's aggregate_stats: count-weighted mean, pooled variance, element-wise min/max.
    agg = {}
    for key in ["observation.state", "action"]:
        parts = [s["stats"][key] for s in ep_stats]
        c = np.array([p["count"][0] for p in parts], dtype=np.float64)
        means = np.array([p["mean"] for p in parts])
        var = np.array([p["std"] for p in parts]) ** 2
        mean = (means * c[:, None]).sum(0) / c.sum()
        v = ((var + (means - mean) ** 2) * c[:, None]).sum(0) / c.sum()
        agg[key] = {"mean": mean.tolist(), "std": np.sqrt(v).tolist()}
    expected["aggregate_stats"] = agg
    (OUT / "lerobot_v21_gr1_expected.json").write_text(json.dumps(expected, indent=1))
    print("wrote", root)


def check(root):
    """Reads a dataset written by `wmunit data gen` with LeRobot's own stack."""
    root = pathlib.Path(root)
    info = json.loads((root / "meta/info.json").read_text())
    eps = [json.loads(l) for l in (root / "meta/episodes.jsonl").read_text().splitlines() if l.strip()]
    feats = info["features"]
    for ep in eps:
        i = ep["episode_index"]
        path = root / info["data_path"].format(episode_chunk=i // info["chunks_size"], episode_index=i)
        schema = pq.read_schema(path)
        for name, f in feats.items():
            if f["dtype"] == "video":
                vp = root / info["video_path"].format(episode_chunk=i // info["chunks_size"], video_key=name, episode_index=i)
                n = len(decode(vp))
                assert n == ep["length"], (vp, n, ep["length"])
                continue
            t = schema.field(name).type
            want = f"fixed_size_list<item: {f['dtype'].replace('float32', 'float')}>[{f['shape'][0]}]" if f["shape"] != [1] else f["dtype"].replace("float32", "float")
            assert str(t) == want, (name, str(t), want)
        hf = datasets.load_dataset("parquet", data_files=str(path), split="train")
        assert len(hf) == ep["length"]
        assert hf[0]["frame_index"] == 0 and hf[0]["episode_index"] == i
    print(f"{root}: {len(eps)} episodes read by datasets {datasets.__version__} / pyarrow, schema as LeRobot writes it")


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--check", metavar="DIR")
    a = ap.parse_args()
    check(a.check) if a.check else make()
