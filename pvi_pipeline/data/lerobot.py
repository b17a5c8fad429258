"""LeRobot datasets: read v3.0 and v2.1, write v3.0 (the `data/` contract in docs/contracts.md).

The reader lives in `lerobot_reader.py`, the writer in `lerobot_writer.py`, shared layout facts in
`lerobot_format.py`; this module is the one import point.
"""

from pvi_pipeline.data.lerobot_format import DatasetError
from pvi_pipeline.data.lerobot_reader import (
    DatasetInfo,
    iter_episodes,
    load_episode,
    open_dataset,
    verify_episode_files,
)
from pvi_pipeline.data.lerobot_writer import DatasetSchema, LeRobotWriter
from pvi_pipeline.data.video import VideoSpec

__all__ = [
    "DatasetError",
    "DatasetInfo",
    "DatasetSchema",
    "LeRobotWriter",
    "VideoSpec",
    "iter_episodes",
    "load_episode",
    "open_dataset",
    "verify_episode_files",
]
