"""LeRobot datasets (the v3.0 layout, and v2.1) as demonstrations, without the `lerobot`
package (its releases pin an older torch).

v3.0, as LeRobot writes it:

    meta/info.json                      codebase_version, fps, features {name: dtype, shape}
    meta/stats.json                     per feature: mean, std, min, max
    meta/tasks.parquet                  task_index + the task string
    meta/episodes/chunk-*/file-*.parquet  per episode: length, tasks, data/{chunk,file}_index,
                                        dataset_{from,to}_index, videos/<key>/{chunk_index,
                                        file_index, from_timestamp, to_timestamp}
    data/chunk-*/file-*.parquet         one row per frame: features, episode_index,
                                        frame_index, index, task_index (several episodes/file)
    videos/<key>/chunk-*/file-*.mp4     frames of several episodes, one after the other

v2.1 keeps one parquet file and one mp4 per episode and its metadata in
meta/{episodes,tasks}.jsonl. Numeric features become observations, `action` the actions,
`video` features camera images, decoded by PyAV, resized to `image_size` and cached as
.npy (decoding is the slow part: once per video and size). An observation's key is its
feature name without `observation.` and with `_` for `.` (`observation.state` → `state`,
`observation.images.top` → `images_top`): dots cannot name a torch module.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

VERSIONS = ("v2.1", "v3.0")
BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def obs_key(feature: str) -> str:
    """The observation key of a LeRobot feature (see the module docstring)."""
    return feature.removeprefix("observation.").replace(".", "_")


@dataclass
class LeRobotData:
    """What training needs from a dataset: episodes, their tasks and the statistics."""

    root: Path
    fps: float
    features: dict[str, dict[str, Any]]  # meta/info.json's, for the features read
    episodes: list[tuple[str, np.ndarray, dict[str, np.ndarray]]]  # (task, actions, obs)
    episode_index: list[int]
    stats: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # by feature

    @property
    def tasks(self) -> list[str]:
        return list(dict.fromkeys(task for task, _, _ in self.episodes))

    def obs_shapes(self) -> dict[str, tuple[int, ...]]:
        return {k: tuple(v.shape[1:]) for k, v in self.episodes[0][2].items()}

    def action_range(self) -> tuple[list[float], list[float]]:
        """Per-dimension min and max of `action`: meta/stats.json's, else the episodes'."""
        if "action" in self.stats and {"min", "max"} <= set(self.stats["action"]):
            s = self.stats["action"]
            return s["min"].tolist(), s["max"].tolist()
        actions = np.concatenate([a for _, a, _ in self.episodes])
        return actions.min(0).tolist(), actions.max(0).tolist()


def resolve_root(path_or_repo_id: str | os.PathLike[str]) -> Path:
    """A local dataset folder, or a Hub dataset repo id found in (or fetched into)
    huggingface_hub's cache."""
    path = Path(path_or_repo_id)
    if path.is_dir():
        return path
    text = str(path_or_repo_id)
    if text.count("/") != 1 or text.startswith((".", "/")):
        raise FileNotFoundError(f"LeRobot dataset {text}: no such folder (nor a Hub repo id)")
    from huggingface_hub import snapshot_download

    try:
        return Path(snapshot_download(text, repo_type="dataset"))
    except Exception as e:  # offline and not cached, no such repo, ...
        raise FileNotFoundError(
            f"LeRobot dataset {text}: not a local folder, and the Hub dataset cannot be had "
            f"({type(e).__name__}: {e})"
        ) from e


def read_info(root: Path) -> dict[str, Any]:
    """meta/info.json, checked: a known version, fps, and a dtype and shape per feature."""
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: {root} is not a LeRobot dataset")
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from e
    version = info.get("codebase_version")
    if version not in VERSIONS:
        raise ValueError(f"{path}: codebase_version {version!r}; readable: {VERSIONS}")
    for key in ("fps", "features", "data_path"):
        if key not in info:
            raise ValueError(f"{path}: no {key!r}")
    for name, feature in info["features"].items():
        for key in ("dtype", "shape"):
            if key not in feature:
                raise ValueError(f"{path}: feature {name!r} has no {key!r}")
    if "action" not in info["features"]:
        raise ValueError(f"{path}: no 'action' feature to learn")
    return info


def default_obs_features(info: dict[str, Any]) -> list[str]:
    """What a policy observes unless told: every numeric `observation.*` feature and every
    video feature."""
    return [
        n
        for n, f in info["features"].items()
        if (n.startswith("observation.") and f["dtype"] in ("float32", "float64"))
        or f["dtype"] == "video"
    ]


def dataset_tasks(path_or_repo_id: str | os.PathLike[str]) -> list[str]:
    """The task strings of a dataset, by task index (meta/tasks.*)."""
    root = resolve_root(path_or_repo_id)
    tasks = _tasks(root, read_info(root))
    return [tasks[i] for i in sorted(tasks)]


def read_lerobot(
    path_or_repo_id: str | os.PathLike[str],
    obs_features: Sequence[str] | None = None,
    image_size: int | None = 128,
    episodes: Sequence[int] | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
) -> LeRobotData:
    """The episodes of a LeRobot dataset. `obs_features`: feature names to observe
    (default: every numeric `observation.*` and every video feature); `image_size`: frames
    resized to that square (None: as stored); `episodes`: only those episode indices;
    `cache_dir`: where decoded frames are kept (default ~/.cache/skillquest/lerobot)."""
    root = resolve_root(path_or_repo_id)
    info = read_info(root)
    features = info["features"]
    if obs_features is None:
        obs_features = default_obs_features(info)
    unknown = [n for n in obs_features if n not in features]
    if unknown:
        raise ValueError(
            f"{root}: no feature(s) {unknown} in meta/info.json (it has {sorted(features)})"
        )
    for name in obs_features:
        if features[name]["dtype"] == "image":
            raise ValueError(
                f"{root}: feature {name!r} is stored as images in parquet; only video and "
                "numeric features are read"
            )
    meta = _episodes_meta(root, info)
    tasks = _tasks(root, info)
    indices = sorted(meta)
    if indices != list(range(len(indices))):
        missing = sorted(set(range(max(indices) + 1)) - set(indices))
        raise ValueError(f"{root}: episode index gaps in the episode metadata: {missing} missing")
    wanted = indices if episodes is None else list(episodes)
    absent = [e for e in wanted if e not in meta]
    if absent:
        raise ValueError(f"{root}: no episodes {absent} (it has 0..{len(indices) - 1})")
    numeric = [n for n in obs_features if features[n]["dtype"] != "video"]
    videos = [n for n in obs_features if features[n]["dtype"] == "video"]
    table = _frames(root, info, meta, wanted, ["action", *numeric])
    cache = Path(cache_dir or Path.home() / ".cache" / "skillquest" / "lerobot")
    frames = {v: _video_frames(root, info, meta, wanted, v, image_size, cache) for v in videos}
    out = []
    for e in wanted:
        rows = table[e]
        obs = {obs_key(n): rows[n] for n in numeric}
        for v in videos:
            obs[obs_key(v)] = frames[v][e]
        task_names = meta[e].get("tasks") or []
        task = task_names[0] if task_names else tasks[int(rows["task_index"][0])]
        out.append((task, rows["action"].astype(np.float32), obs))
    stats = _stats(root)
    return LeRobotData(
        root=root,
        fps=float(info["fps"]),
        features={n: features[n] for n in ["action", *obs_features]},
        episodes=out,
        episode_index=wanted,
        stats=stats,
    )


def _parquet(path: Path) -> Any:
    import pyarrow.parquet as pq

    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (named by the dataset's metadata)")
    try:
        return pq.read_table(path)
    except Exception as e:  # pyarrow's errors for a truncated or foreign file
        raise ValueError(f"{path} is not a readable parquet file: {e}") from e


def _jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: the dataset's metadata is incomplete")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _episodes_meta(root: Path, info: dict) -> dict[int, dict[str, Any]]:
    """episode index -> its metadata row."""
    if info["codebase_version"] == "v2.1":
        rows = _jsonl(root / "meta" / "episodes.jsonl")
    else:
        files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise FileNotFoundError(
                f"{root / 'meta' / 'episodes'}: no chunk-*/file-*.parquet: the dataset's "
                "episode metadata is missing"
            )
        rows = [row for f in files for row in _parquet(f).to_pylist()]
    meta = {}
    for row in rows:
        if "episode_index" not in row or "length" not in row:
            raise ValueError(f"{root}: an episode metadata row lacks episode_index or length")
        meta[int(row["episode_index"])] = row
    return meta


def _tasks(root: Path, info: dict) -> dict[int, str]:
    if info["codebase_version"] == "v2.1":
        rows = _jsonl(root / "meta" / "tasks.jsonl")
    else:
        rows = _parquet(root / "meta" / "tasks.parquet").to_pylist()
    tasks = {}
    for row in rows:
        # LeRobot writes the task string as the pandas index of tasks.parquet.
        text = row.get("task", row.get("__index_level_0__"))
        tasks[int(row["task_index"])] = str(text)
    return tasks


def _stats(root: Path) -> dict[str, dict[str, np.ndarray]]:
    path = root / "meta" / "stats.json"
    if not path.is_file():
        return {}
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from e
    return {
        name: {k: np.asarray(v, dtype=np.float64).reshape(-1) for k, v in s.items()}
        for name, s in raw.items()
        if isinstance(s, dict)
    }


def _column(table: Any, name: str, shape: Sequence[int], path: Path) -> np.ndarray:
    """A feature column as an (N, *shape) array (list columns flattened, scalars kept)."""
    import pyarrow as pa

    if name not in table.column_names:
        raise ValueError(f"{path}: no column {name!r} (it has {table.column_names})")
    column = table.column(name).combine_chunks()
    n = len(column)
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type):
        values = np.asarray(column.flatten())
    else:
        values = np.asarray(column)
    size = int(np.prod(shape)) if shape else 1
    if values.size != n * size:
        raise ValueError(
            f"{path}: column {name!r} holds {values.size // max(n, 1)} values per row, "
            f"meta/info.json says shape {list(shape)}"
        )
    return values.reshape(n, *shape) if list(shape) != [1] else values.reshape(n, 1)


def _data_files(root: Path, info: dict, meta: dict, episodes: Sequence[int]) -> list[Path]:
    template = info["data_path"]
    chunks = info.get("chunks_size", 1000)
    files = []
    for e in episodes:
        m = meta[e]
        if info["codebase_version"] == "v2.1":
            name = template.format(episode_chunk=e // chunks, episode_index=e)
        else:
            name = template.format(
                chunk_index=int(m["data/chunk_index"]), file_index=int(m["data/file_index"])
            )
        files.append(root / name)
    return list(dict.fromkeys(files))


def _frames(
    root: Path, info: dict, meta: dict, episodes: Sequence[int], names: Sequence[str]
) -> dict[int, dict[str, np.ndarray]]:
    """episode -> feature -> (length, *shape), rows in frame order, checked against the
    episode metadata (length, contiguous frame indices)."""
    features = info["features"]
    wanted = set(episodes)
    parts: dict[int, dict[str, list[np.ndarray]]] = {}
    for path in _data_files(root, info, meta, episodes):
        table = _parquet(path)
        episode = _column(table, "episode_index", [1], path)[:, 0].astype(np.int64)
        frame = _column(table, "frame_index", [1], path)[:, 0].astype(np.int64)
        task = _column(table, "task_index", [1], path)[:, 0].astype(np.int64)
        columns = {n: _column(table, n, features[n]["shape"], path) for n in names}
        for e in np.unique(episode):
            if int(e) not in wanted:
                continue
            rows = np.nonzero(episode == e)[0]
            rows = rows[np.argsort(frame[rows], kind="stable")]
            got = parts.setdefault(int(e), {n: [] for n in [*names, "frame_index", "task_index"]})
            got["task_index"].append(task[rows])
            got["frame_index"].append(frame[rows])
            for n in names:
                got[n].append(columns[n][rows])
    out = {}
    for e in episodes:
        if e not in parts:
            raise ValueError(f"{root}: episode {e} has no rows in its data file(s)")
        arrays = {n: np.concatenate(v) for n, v in parts[e].items()}
        length = int(meta[e]["length"])
        if not np.array_equal(arrays["frame_index"], np.arange(length)):
            raise ValueError(
                f"{root}: episode {e} has frame indices {_span(arrays['frame_index'])} in its "
                f"data, its metadata says {length} frames (0..{length - 1})"
            )
        for n in names:
            if not np.isfinite(arrays[n]).all():
                raise ValueError(f"{root}: episode {e}, feature {n!r} is not finite")
        out[e] = arrays
    return out


def _span(values: np.ndarray) -> str:
    return f"{values.min()}..{values.max()} ({len(values)} rows)" if len(values) else "none"


def _video_frames(
    root: Path,
    info: dict,
    meta: dict,
    episodes: Sequence[int],
    feature: str,
    size: int | None,
    cache: Path,
) -> dict[int, np.ndarray]:
    """episode -> (length, 3, H, W) uint8 frames of a video feature."""
    fps = float(info["fps"])
    chunks = info.get("chunks_size", 1000)
    if not info.get("video_path"):
        raise ValueError(f"{root}: feature {feature!r} is a video but info.json has no video_path")
    by_file: dict[Path, list[tuple[int, float, float]]] = {}
    for e in episodes:
        m = meta[e]
        length = int(m["length"])
        if info["codebase_version"] == "v2.1":
            name = info["video_path"].format(
                episode_chunk=e // chunks, video_key=feature, episode_index=e
            )
            start, end = 0.0, length / fps
        else:
            prefix = f"videos/{feature}/"
            name = info["video_path"].format(
                video_key=feature,
                chunk_index=int(m[prefix + "chunk_index"]),
                file_index=int(m[prefix + "file_index"]),
            )
            start, end = float(m[prefix + "from_timestamp"]), float(m[prefix + "to_timestamp"])
        by_file.setdefault(root / name, []).append((e, start, end))
    out = {}
    for path, spans in by_file.items():
        frames, times = _decoded(path, size, cache)
        for e, start, end in spans:
            # A frame belongs to [start, end) by its presentation time, half a frame's leeway.
            keep = (times >= start - 0.5 / fps) & (times < end - 0.5 / fps)
            length = int(meta[e]["length"])
            if keep.sum() != length:
                raise ValueError(
                    f"{path}: episode {e} has {int(keep.sum())} video frames in "
                    f"[{start:.3f}, {end:.3f}) s, its table {length} rows: the video is "
                    f"{'shorter' if keep.sum() < length else 'longer'} than its table"
                )
            out[e] = frames[keep]
    return out


def _decoded(path: Path, size: int | None, cache: Path) -> tuple[np.ndarray, np.ndarray]:
    """Every frame of an mp4 as (N, 3, H, W) uint8 and its presentation times (s), decoded
    once per file and size into `cache`."""
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (named by the dataset's metadata)")
    stat = path.stat()
    key = hashlib.sha256(f"{path.resolve()}:{stat.st_size}:{stat.st_mtime_ns}:{size}".encode())
    stem = cache / key.hexdigest()[:24]
    frames_file, times_file = stem.with_suffix(".frames.npy"), stem.with_suffix(".times.npy")
    if frames_file.is_file() and times_file.is_file():
        return np.load(frames_file, mmap_mode="r"), np.load(times_file)
    import av

    try:
        container = av.open(str(path))
    except av.FFmpegError as e:
        raise ValueError(f"{path} is not a readable video: {e}") from e
    frames, times = [], []
    # One reformatter for the file: it keeps its scaling context from frame to frame.
    reformatter = av.video.reformatter.VideoReformatter()
    with container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        total = stream.frames or None
        for frame in tqdm(container.decode(stream), total=total, desc=f"decode {path.name}"):
            width, height = (size, size) if size is not None else (frame.width, frame.height)
            rgb = reformatter.reformat(frame, width=width, height=height, format="rgb24")
            frames.append(rgb.to_ndarray().transpose(2, 0, 1))
            times.append(float(frame.time))
    array, stamps = np.stack(frames), np.asarray(times)
    cache.mkdir(parents=True, exist_ok=True)
    for target, value in ((frames_file, array), (times_file, stamps)):
        tmp = target.with_name(target.name + f".{os.getpid()}.tmp.npy")
        np.save(tmp, value)
        os.replace(tmp, target)
    return array, stamps
