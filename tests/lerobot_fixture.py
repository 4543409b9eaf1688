"""Writes small LeRobot datasets in the documented layouts (v3.0; v2.1), for the tests and
the README's "Your own data" example:

    python tests/lerobot_fixture.py OUT_DIR

v3.0 as LeRobot's format description has it (huggingface/lerobot, `LeRobotDataset:v3.0`):
meta/info.json (codebase_version, fps, features with dtype/shape/names, data_path and
video_path templates over chunk_index/file_index), meta/stats.json, meta/tasks.parquet (the
task string as the pandas index, task_index), meta/episodes/chunk-000/file-000.parquet (one
row per episode: length, tasks, data and video file indices, dataset_from/to_index,
videos/<key>/from/to_timestamp), data/chunk-000/file-*.parquet holding several episodes
each, and videos/<key>/chunk-000/file-*.mp4 with several episodes one after the other
(encoded with PyAV).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

FPS = 10
STATE_DIM = 6
ACTION_DIM = 3
IMAGE = (24, 32)  # height, width of the camera
TASKS = ("pick up the red cube", "open the drawer")
CAMERA = "observation.images.front"


def make_episodes(
    lengths: tuple[int, ...] = (37, 45, 29, 52), seed: int = 0, image: tuple[int, int] = IMAGE
) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """(task, actions (T, 3), state (T, 6), frames (T, H, W, 3) uint8) per episode. The
    actions are in a robot's units, far from [-1, 1] (two joints in radians around 1.5, a
    gripper opening in 0..80), so that training needs action normalization."""
    rng = np.random.default_rng(seed)
    episodes = []
    for i, n in enumerate(lengths):
        t = np.linspace(0, 1, n)[:, None]
        joints = 1.5 + 0.6 * np.sin(2 * np.pi * (t + rng.uniform(0, 1, (1, 2))))
        gripper = 40 + 40 * np.cos(2 * np.pi * t + rng.uniform(0, 6))
        actions = np.concatenate([joints, gripper], 1).astype(np.float32)
        state = rng.normal(size=(n, STATE_DIM)).astype(np.float32) + actions[:, :1]
        # Smooth frames (a colour that drifts, a bar that moves): little codec error.
        frames = np.zeros((n, *image, 3), dtype=np.uint8)
        for k in range(n):
            frames[k] = (40 + 150 * k / n, 90, 200 - 120 * k / n)
            col = int((image[1] - 4) * k / n)
            frames[k, :, col : col + 4] = 255
        episodes.append((TASKS[i % len(TASKS)], actions, state, frames))
    return episodes


def _encode(path: Path, frames: list[np.ndarray]) -> None:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=FPS)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "10", "bf": "0"}
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _features(image: tuple[int, int] = IMAGE) -> dict:
    return {
        "observation.state": {"dtype": "float32", "shape": [STATE_DIM], "names": None},
        "action": {"dtype": "float32", "shape": [ACTION_DIM], "names": ["j1", "j2", "grip"]},
        CAMERA: {
            "dtype": "video",
            "shape": [*image, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": image[0],
                "video.width": image[1],
                "video.codec": "h264",
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": FPS,
                "video.channels": 3,
                "has_audio": False,
            },
        },
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }


def _stats(episodes) -> dict:
    out = {}
    for name, column in (("action", 1), ("observation.state", 2)):
        values = np.concatenate([e[column] for e in episodes]).astype(np.float64)
        out[name] = {
            "mean": values.mean(0).tolist(),
            "std": values.std(0).tolist(),
            "min": values.min(0).tolist(),
            "max": values.max(0).tolist(),
            "count": [len(values)],
        }
    return out


def _frame_table(episodes, numbers: list[int], first_index: int):
    import pyarrow as pa

    columns: dict[str, list] = {k: [] for k in ("action", "observation.state")}
    columns.update({k: [] for k in ("timestamp", "frame_index", "episode_index", "index")})
    columns["task_index"] = []
    index = first_index
    for e in numbers:
        task, actions, state, _ = episodes[e]
        for k in range(len(actions)):
            columns["action"].append(actions[k].tolist())
            columns["observation.state"].append(state[k].tolist())
            columns["timestamp"].append(k / FPS)
            columns["frame_index"].append(k)
            columns["episode_index"].append(e)
            columns["index"].append(index)
            columns["task_index"].append(TASKS.index(task))
            index += 1
    schema = pa.schema(
        [
            ("action", pa.list_(pa.float32(), ACTION_DIM)),
            ("observation.state", pa.list_(pa.float32(), STATE_DIM)),
            ("timestamp", pa.float32()),
            ("frame_index", pa.int64()),
            ("episode_index", pa.int64()),
            ("index", pa.int64()),
            ("task_index", pa.int64()),
        ]
    )
    return pa.table(columns, schema=schema)


def write_v30(root: Path, episodes, per_file: int = 2) -> Path:
    """Episodes packed `per_file` to a data file and to a video file."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    info = {
        "codebase_version": "v3.0",
        "robot_type": "synthetic",
        "total_episodes": len(episodes),
        "total_frames": sum(len(e[1]) for e in episodes),
        "total_tasks": len(TASKS),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": FPS,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": _features(episodes[0][3].shape[1:3]),
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (root / "meta" / "stats.json").write_text(json.dumps(_stats(episodes), indent=4))
    tasks = pa.table({"task_index": list(range(len(TASKS))), "__index_level_0__": list(TASKS)})
    pq.write_table(tasks, root / "meta" / "tasks.parquet")
    rows, index = [], 0
    for f, start in enumerate(range(0, len(episodes), per_file)):
        numbers = list(range(start, min(start + per_file, len(episodes))))
        table = _frame_table(episodes, numbers, index)
        path = root / info["data_path"].format(chunk_index=0, file_index=f)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        video = root / info["video_path"].format(video_key=CAMERA, chunk_index=0, file_index=f)
        _encode(video, [frame for e in numbers for frame in episodes[e][3]])
        seconds = 0.0
        for e in numbers:
            task, actions, _, _ = episodes[e]
            n = len(actions)
            rows.append(
                {
                    "episode_index": e,
                    "tasks": [task],
                    "length": n,
                    "data/chunk_index": 0,
                    "data/file_index": f,
                    "dataset_from_index": index,
                    "dataset_to_index": index + n,
                    f"videos/{CAMERA}/chunk_index": 0,
                    f"videos/{CAMERA}/file_index": f,
                    f"videos/{CAMERA}/from_timestamp": seconds,
                    f"videos/{CAMERA}/to_timestamp": seconds + n / FPS,
                    "meta/episodes/chunk_index": 0,
                    "meta/episodes/file_index": 0,
                }
            )
            index += n
            seconds += n / FPS
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    return root


def write_v21(root: Path, episodes) -> Path:
    """One parquet file and one mp4 per episode, metadata in JSON lines."""
    import pyarrow.parquet as pq

    root = Path(root)
    (root / "meta").mkdir(parents=True, exist_ok=True)
    info = {
        "codebase_version": "v2.1",
        "robot_type": "synthetic",
        "total_episodes": len(episodes),
        "total_frames": sum(len(e[1]) for e in episodes),
        "total_tasks": len(TASKS),
        "total_videos": len(episodes),
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": FPS,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/"
        "episode_{episode_index:06d}.mp4",
        "features": _features(episodes[0][3].shape[1:3]),
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (root / "meta" / "stats.json").write_text(json.dumps(_stats(episodes), indent=4))
    tasks = [{"task_index": i, "task": t} for i, t in enumerate(TASKS)]
    (root / "meta" / "tasks.jsonl").write_text("".join(json.dumps(t) + "\n" for t in tasks))
    lines, index = [], 0
    for e, (task, actions, _, frames) in enumerate(episodes):
        path = root / info["data_path"].format(episode_chunk=0, episode_index=e)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_frame_table(episodes, [e], index), path)
        video = info["video_path"].format(episode_chunk=0, video_key=CAMERA, episode_index=e)
        _encode(root / video, list(frames))
        lines.append(json.dumps({"episode_index": e, "tasks": [task], "length": len(actions)}))
        index += len(actions)
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    return root


if __name__ == "__main__":
    out = write_v30(
        Path(sys.argv[1] if len(sys.argv) > 1 else "data/lerobot-fixture"), make_episodes()
    )
    print(f"LeRobot v3.0 dataset with {len(make_episodes())} episodes in {out}")
