"""LeRobot layout facts shared by the reader and the writer (docs/reference/lerobot_format.md §2).

Paths, default features, the `DatasetError` type and the small Arrow helpers both sides need.
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pvi_pipeline.atomic import replacing
from pvi_pipeline.errors import UserError

V30 = "v3.0"
V21 = "v2.1"

# v3.0 path templates (src/lerobot/datasets/utils.py).
DATA_PATH_V30 = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH_V30 = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH_V30 = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
# v2.1 path templates (tag v0.3.3): one parquet and one mp4 per episode.
DATA_PATH_V21 = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
VIDEO_PATH_V21 = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"

CHUNKS_SIZE = 1000  # files per chunk directory (v3.0) / episodes per chunk (v2.1)

# The five features LeRobot adds to every dataset (utils/constants.py::DEFAULT_FEATURES).
DEFAULT_FEATURES: dict[str, dict] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

# Files of our own (LeRobot ignores unknown files under meta/).
SEEDS_FILE = "meta/pvi_seeds.json"
WRITER_FILE = "meta/pvi_writer.json"
COMMITS_DIR = "meta/pvi_commits"


class DatasetError(UserError, ValueError):
    """A dataset that does not match the LeRobot format; names the file, episode and field."""

    def __init__(self, file: str | Path, episode: int | None, field: str | None, reason: str):
        self.file = str(file)
        self.episode = episode
        self.field = field
        self.reason = reason
        where = [f"episode {episode}"] * (episode is not None) + [f"field {field!r}"] * (field is not None)
        super().__init__(": ".join([self.file, ", ".join(where), reason] if where else [self.file, reason]))

    def __reduce__(self):  # picklable across Dask/multiprocessing workers
        return (type(self), (self.file, self.episode, self.field, self.reason))


# LeRobot's defaults for the v3.0 rollover thresholds (utils.py DEFAULT_*_FILE_SIZE_IN_MB).
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
BYTES_PER_MB = 1024**2  # LeRobot's get_file_size_in_mb divides by 1024**2


def chunk_file(position: int, chunks_size: int = CHUNKS_SIZE) -> tuple[int, int]:
    """(chunk_index, file_index) of the `position`-th file of a stream (v3.0 rollover rule)."""
    return position // chunks_size, position % chunks_size


def next_chunk_file(chunk_index: int, file_index: int, chunks_size: int = CHUNKS_SIZE) -> tuple[int, int]:
    """The file after (chunk_index, file_index) (LeRobot `update_chunk_file_indices`)."""
    if file_index >= chunks_size - 1:
        return chunk_index + 1, 0
    return chunk_index, file_index + 1


# Every parquet file the writer makes carries a CRC per page, so the reader
# (`page_checksum_verification=True`) refuses a page whose bytes changed.
PARQUET_WRITE_OPTIONS = {"compression": "snappy", "use_dictionary": True, "write_page_checksum": True}


def write_parquet_atomic(path: Path, table: pa.Table) -> None:
    with replacing(path) as tmp:
        pq.write_table(table, tmp, **PARQUET_WRITE_OPTIONS)


def tasks_table(tasks: list[str]) -> pa.Table:
    """`meta/tasks.parquet` as pandas writes `DataFrame({'task_index'}, index=Index(tasks, name='task'))`.

    LeRobot reads it with `pd.read_parquet` and looks tasks up by the index, so the pandas metadata
    that marks `task` as the index is required; it is written by hand to avoid a pandas dependency.
    """
    table = pa.table(
        {"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())}
    )
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            }
        ],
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
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def vector_array(values, dim: int) -> pa.FixedSizeListArray:
    """float32 [N, dim] -> Arrow fixed_size_list<float32>[dim] (HF `Sequence(length=dim)`)."""
    flat = pa.array(values.reshape(-1), pa.float32())
    return pa.FixedSizeListArray.from_arrays(flat, dim)
