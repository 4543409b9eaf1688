"""Reading a LeRobot dataset: the first read (parquet + decoding every mp4 frame with PyAV,
resized) against a cached one (the decoded frames from .npy), back to back.

    python benchmarks/lerobot_read.py [--episodes 20] [--length 200] [--size 96,128]

Writes a synthetic v3.0 dataset (tests/lerobot_fixture.py) with that many episodes and
camera size into a temporary folder; prints JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from lerobot_fixture import make_episodes, write_v30

from skillquest.data.lerobot import read_lerobot


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--length", type=int, default=200)
    parser.add_argument("--size", default="96,128", help="camera height,width")
    parser.add_argument("--image-size", type=int, default=128, help="frames resized to this")
    args = parser.parse_args()
    height, width = map(int, args.size.split(","))
    with tempfile.TemporaryDirectory() as tmp:
        episodes = make_episodes((args.length,) * args.episodes, image=(height, width))
        root = write_v30(Path(tmp) / "data", episodes, per_file=5)
        times = {}
        for name in ("first read (decode)", "cached read"):
            start = time.perf_counter()
            data = read_lerobot(root, image_size=args.image_size, cache_dir=Path(tmp) / "cache")
            times[name] = round(time.perf_counter() - start, 3)
        frames = sum(len(e[1]) for e in data.episodes)
    print(
        json.dumps(
            {
                "episodes": args.episodes,
                "frames": frames,
                "camera": [height, width],
                "image_size": args.image_size,
                "seconds": times,
                "frames_per_s": {k: round(frames / v) for k, v in times.items()},
                "speedup_cached": round(times["first read (decode)"] / times["cached read"], 1),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
