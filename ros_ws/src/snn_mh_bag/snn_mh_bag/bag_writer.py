"""rosbag2 (format version 9) writing with crash-safe flushing, on top of the rosbags library.

No rclpy here: the recorder node hands over topic names, type names, type hashes, offered QoS
(as rosbags Qos tuples) and raw CDR bytes.

Crash safety: rosbags buffers MCAP messages in a pending chunk (up to 1 MiB) and sqlite3
inserts in an open transaction until close(). `flush()` closes the pending MCAP chunk / commits
the transaction and fsyncs, so a SIGKILLed recorder loses at most what arrived since the last
flush (the recorder flushes every `flush_period_s`); `snn_mh_bag.recover` then rebuilds the bag.
"""

from __future__ import annotations

import os
from pathlib import Path

from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
BAG_VERSION = 9  # ROS 2 Jazzy
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


class BagWriter:
    def __init__(self, path: str | Path, storage: str = "mcap"):
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
        self.path = Path(path)
        self.storage = storage
        self.writer = Writer(self.path, version=BAG_VERSION, storage_plugin=STORAGES[storage])
        self.writer.open()
        self.connections = {}
        self.counts: dict[str, int] = {}

    def add_topic(self, topic: str, msgtype: str, type_hash: str | None, offered_qos: list) -> None:
        """Register a topic; msgtype like 'std_msgs/msg/String'.

        The definition comes from the Jazzy typestore; the hash is the one the publishers
        offered on the graph (RIHS01_...) when known, else the typestore's.
        """
        msgdef, _ = TYPESTORE.generate_msgdef(msgtype, ros_version=2)
        rihs01 = type_hash or TYPESTORE.hash_rihs01(msgtype)
        self.connections[topic] = self.writer.add_connection(
            topic, msgtype, msgdef=msgdef, rihs01=rihs01, offered_qos_profiles=offered_qos
        )
        self.counts[topic] = 0

    def has_topic(self, topic: str) -> bool:
        return topic in self.connections

    def write(self, topic: str, timestamp_ns: int, data: bytes) -> None:
        self.writer.write(self.connections[topic], timestamp_ns, data)
        self.counts[topic] += 1

    def flush(self) -> None:
        """Make everything written so far durable (see module docstring)."""
        storage = self.writer.storage
        if self.storage == "mcap":
            if storage.chunk.bio.tell():
                storage.close_chunk()
            storage.bio.flush()
            os.fsync(storage.bio.fileno())
        else:
            storage.conn.commit()

    def close(self) -> None:
        """Write the summary and metadata.yaml; the bag is complete afterwards."""
        self.writer.close()
