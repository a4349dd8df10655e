"""Recorded dances in and out: ROS bags and tables (CSV / Parquet), next to the ``.npz`` files.

Every reader returns a :class:`~danceestim.data.Dataset` (forces float32, padded with zeros to
the longest dance); every writer writes into a temp folder and renames it into place, so an
interrupted write never leaves a half-written export. What is not stored anywhere: padding
beyond a dance's ``n_samples`` and steps (a dataset reads back padded to its longest dance).
Written bags and Parquet files carry a SHA-256 of their content (:data:`DIGEST_KEY`), checked
on read; files written by other tools, which have none, read without the check.

The optional packages are imported only when used, so ``import danceestim.io`` loads neither:
ROS bags need ``rosbags`` (``pip install "danceestim[rosbag]"``), Parquet needs ``pyarrow``
(``pip install "danceestim[parquet]"``).

Modules, each documenting its format:

* ``rosbag``: ROS 2 rosbag2 (MCAP or SQLite3 storage) and ROS 1 ``.bag``, one dance a bag
  (:func:`read_rosbag`, :func:`write_rosbag`; the topics :data:`WRENCH_TOPIC`,
  :data:`STEP_TOPIC`, :data:`INFO_TOPIC`).
* ``tables``: a samples table and a steps table, CSV or Parquet (:func:`read_table`,
  :func:`write_table`; the columns :data:`SAMPLE_COLUMNS`, :data:`STEP_COLUMNS`,
  :data:`CLOSED_LOOP_COLUMNS`).
* ``dispatch``: :func:`read_dataset` / :func:`write_dataset`, by a path / a format name
  (:data:`FORMATS`).
* package-private: ``_common`` (dances to a Dataset, step names, argument checks),
  ``_digests`` (the SHA-256 of written files), ``_folders`` (crash-safe export folders).

Public API: the names below, re-exported here; outside code imports them from
``danceestim.io``, never the package-private modules or names.

Imports: this package's modules only.
"""

from danceestim.io._digests import DIGEST_KEY
from danceestim.io.dispatch import FORMATS, read_dataset, write_dataset
from danceestim.io.rosbag import END, INFO_TOPIC, MARK_KEY, STEP_TOPIC, WRENCH_TOPIC, read_rosbag, write_rosbag
from danceestim.io.tables import (
    CLOSED_LOOP_COLUMNS,
    SAMPLE_COLUMNS,
    STEP_COLUMNS,
    TABLE_FORMATS,
    read_table,
    write_table,
)

__all__ = [
    "CLOSED_LOOP_COLUMNS", "DIGEST_KEY", "END", "FORMATS", "INFO_TOPIC", "MARK_KEY", "SAMPLE_COLUMNS", "STEP_COLUMNS",
    "STEP_TOPIC", "TABLE_FORMATS", "WRENCH_TOPIC", "read_dataset", "read_rosbag", "read_table", "write_dataset",
    "write_rosbag", "write_table",
]
