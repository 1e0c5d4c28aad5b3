"""Episode bags: the one writer and reader of the project, labels and the dataset catalog.

One rosbag2 directory (metadata.yaml version 9, one MCAP file) per episode under
``<bag_root>/<dataset>/<episode_id>/``, readable by ``ros2 bag``, Foxglove and the ``mcap``
library; episode facts (kind, task, label) in ``metadata.yaml`` ``custom_data``
(:mod:`athena_ros.episodes.facts`), so a copied bag carries its label. ALOHA/ACT HDF5
episodes read through the same interface: one reader per format
(:mod:`athena_ros.episodes.readers`). No rclpy.
"""

from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import InvalidNameError, episode_dir, new_episode_id, validate_name
from athena_ros.episodes.labels import set_label
from athena_ros.episodes.reader import (
    OBS_DIM,
    Episode,
    EpisodeInfo,
    list_episodes,
    load_episodes,
    read_episode,
)
from athena_ros.episodes.writer import EpisodeWriter, write_episode

__all__ = [
    "OBS_DIM",
    "Episode",
    "EpisodeError",
    "EpisodeInfo",
    "EpisodeWriter",
    "InvalidNameError",
    "episode_dir",
    "list_episodes",
    "load_episodes",
    "new_episode_id",
    "read_episode",
    "set_label",
    "validate_name",
    "write_episode",
]
