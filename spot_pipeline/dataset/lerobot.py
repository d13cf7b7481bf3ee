"""The LeRobot v3.0 layout, written with pyarrow alone: meta/info.json, meta/tasks.parquet,
meta/episodes/chunk-000/file-000.parquet, meta/stats.json and data/chunk-000/file-000.parquet."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

CODEBASE_VERSION = "v3.0"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = f"data/{CHUNK_FILE}.parquet"
VIDEO_PATH = f"videos/{{video_key}}/{CHUNK_FILE}.mp4"
EPISODES_PATH = f"meta/episodes/{CHUNK_FILE}.parquet"
CHUNKS_SIZE = 1000  # files per chunk
DATA_FILES_SIZE_MB = 100
VIDEO_FILES_SIZE_MB = 200
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
INDEX_FEATURES = {  # what every LeRobot dataset carries
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
ARROW = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}


@dataclass
class Episode:
    """One episode's frames: each feature as an array (T, *shape) and its task."""

    task: str
    values: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(next(iter(self.values.values())))


def write_lerobot(
    root: Path, episodes: list[Episode], features: dict[str, dict], fps: int, robot_type: str | None = None
) -> dict:
    """Write episodes whose values match `features` ({name: {dtype, shape, names}}); returns info.json."""
    root = Path(root)
    tasks = list(dict.fromkeys(e.task for e in episodes))
    features = {**features, **INDEX_FEATURES}
    location = {"chunk_index": 0, "file_index": 0}
    columns: dict[str, list] = {name: [] for name in features}
    start, episode_rows = 0, []
    for index, episode in enumerate(episodes):
        length = len(episode)
        frame_index = np.arange(length)
        values = {
            **episode.values,
            "timestamp": (frame_index / fps).astype(np.float32),
            "frame_index": frame_index,
            "episode_index": np.full(length, index),
            "index": start + frame_index,
            "task_index": np.full(length, tasks.index(episode.task)),
        }
        for name in features:
            columns[name].append(np.asarray(values[name]))
        episode_rows.append(
            {
                "episode_index": index,
                "tasks": [episode.task],
                "length": length,
                "data/chunk_index": 0,
                "data/file_index": 0,
                "dataset_from_index": start,
                "dataset_to_index": start + length,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
                **{
                    f"stats/{name}/{stat}": value
                    for name, stats in _stats({k: values[k] for k in features}, features).items()
                    for stat, value in stats.items()
                },
            }
        )
        start += length
    joined = {name: np.concatenate(parts) for name, parts in columns.items()}
    data = pa.table({name: _column(joined[name], features[name]) for name in features})
    _write(root / DATA_PATH.format(**location), data)
    _write(root / EPISODES_PATH.format(**location), pa.Table.from_pylist(episode_rows))
    _write(root / "meta" / "tasks.parquet", _tasks_table(tasks))
    (root / "meta" / "stats.json").write_text(json.dumps(_stats(joined, features), indent=4))
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": len(episodes),
        "total_frames": int(start),
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILES_SIZE_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_MB,
        "fps": int(fps),
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": DATA_PATH,
        "video_path": None,  # no camera streams: the data is object poses
        "features": features,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return info


def _column(values: np.ndarray, feature: dict) -> pa.Array:
    """A scalar feature (shape [1]) as a plain column, a vector as a fixed-size list, as LeRobot reads."""
    kind = ARROW[feature["dtype"]]
    if list(feature["shape"]) == [1]:
        return pa.array(values.reshape(-1), kind)
    width = int(np.prod(feature["shape"]))
    flat = pa.array(values.reshape(-1).astype(np.dtype(feature["dtype"])), kind)
    return pa.FixedSizeListArray.from_arrays(flat, width)


def _stats(values: dict[str, np.ndarray], features: dict[str, dict]) -> dict[str, dict[str, list]]:
    """min, max, mean, std, count and quantiles per feature, each with the feature's shape."""
    out = {}
    for name in features:
        x = np.asarray(values[name], np.float64).reshape(len(values[name]), -1)  # (T, D)
        out[name] = {
            "min": x.min(axis=0).tolist(),
            "max": x.max(axis=0).tolist(),
            "mean": x.mean(axis=0).tolist(),
            "std": x.std(axis=0).tolist(),
            "count": [len(x)],
            **{f"q{round(q * 100):02d}": np.quantile(x, q, axis=0).tolist() for q in QUANTILES},
        }
    return out


def _tasks_table(tasks: list[str]) -> pa.Table:
    """tasks.parquet: the task string is the (pandas) index, `task_index` the one column."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks)})
    pandas = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas).encode()})


def _write(path: Path, table: pa.Table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="snappy")
