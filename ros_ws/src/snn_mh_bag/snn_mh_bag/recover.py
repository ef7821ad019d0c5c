"""bag_recover: make a bag whose recorder was killed (no metadata.yaml) whole again.

Like `ros2 bag reindex`, plus repair of the storage file: every message that reached the
disk (the recorder flushes every flush_period_s) is read back -- from the complete chunks of
a truncated MCAP file, or from the committed rows of a sqlite3 file -- and written into a
fresh bag with the same topics, types, definitions and offered QoS, then swapped in place.
The damaged original is kept next to it as `<name>.damaged`.

    bag_recover BAG_DIR
"""

from __future__ import annotations

import argparse
import shutil
import sqlite3
import sys
import tempfile
from pathlib import Path

from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.metadata import parse_qos

from snn_mh_bag.bag_writer import BAG_VERSION, TYPESTORE


class Topic:
    def __init__(self, name, msgtype, msgdef, qos_yaml):
        self.name, self.msgtype, self.msgdef, self.qos_yaml = name, msgtype, msgdef, qos_yaml


def read_mcap(path: Path):
    """(topics, messages) from every complete record of a possibly truncated MCAP file."""
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas, topics, messages = {}, {}, []
    with open(path, "rb") as fh:
        reader = StreamReader(fh, skip_magic=False)
        try:
            for record in reader.records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    schema = schemas[record.schema_id]
                    topics[record.id] = Topic(
                        record.topic,
                        schema.name,
                        schema.data.decode(),
                        record.metadata.get("offered_qos_profiles", ""),
                    )
                elif isinstance(record, Message) and record.channel_id in topics:
                    messages.append((record.channel_id, record.log_time, record.data))
        except Exception:  # truncated tail: everything before it has been collected
            pass
    return topics, messages


def read_sqlite(path: Path):
    """Everything a (killed) sqlite3 bag holds.  A killed writer leaves its write-ahead log
    (-wal) and maybe no -shm: sqlite must write to replay it, which a read-only open cannot,
    so the database is read from a copy (with its -wal and -shm) in a temporary folder."""
    with tempfile.TemporaryDirectory() as tmp:
        for suffix in ("", "-wal", "-shm"):
            src = Path(f"{path}{suffix}")
            if src.exists():
                shutil.copy2(src, Path(tmp) / f"bag.db3{suffix}")
        return _read_sqlite_copy(Path(tmp) / "bag.db3")


def _read_sqlite_copy(path: Path):
    conn = sqlite3.connect(str(path))
    try:
        defs = dict(
            conn.execute("SELECT topic_type, encoded_message_definition FROM message_definitions")
        )
        topics = {
            tid: Topic(name, msgtype, defs.get(msgtype, ""), qos)
            for tid, name, msgtype, qos in conn.execute(
                "SELECT id, name, type, offered_qos_profiles FROM topics"
            )
        }
        messages = list(conn.execute("SELECT topic_id, timestamp, data FROM messages ORDER BY id"))
    finally:
        conn.close()
    return topics, messages


def recover(bag: str | Path) -> dict:
    bag = Path(bag)
    if (bag / "metadata.yaml").is_file():
        return {"status": "intact", "messages": None}
    mcaps, dbs = sorted(bag.glob("*.mcap")), sorted(bag.glob("*.db3"))
    if len(mcaps) + len(dbs) != 1:
        raise SystemExit(f"{bag}: expected one .mcap or .db3 file, found {len(mcaps) + len(dbs)}")
    src = (mcaps or dbs)[0]
    topics, messages = read_mcap(src) if mcaps else read_sqlite(src)
    plugin = StoragePlugin.MCAP if mcaps else StoragePlugin.SQLITE3
    scratch = Path(tempfile.mkdtemp(prefix=".recover-", dir=bag.parent))
    damaged = src.with_name(src.name + ".damaged")
    try:  # on any error (a full disk) the bag is left as it was and no scratch folder stays
        tmp = scratch / bag.name  # same name: metadata.yaml names the file <bag>.<ext>
        with Writer(tmp, version=BAG_VERSION, storage_plugin=plugin) as writer:
            conns = {}
            for tid, t in topics.items():
                conns[tid] = writer.add_connection(
                    t.name,
                    t.msgtype,
                    msgdef=t.msgdef or TYPESTORE.generate_msgdef(t.msgtype, ros_version=2)[0],
                    rihs01=TYPESTORE.hash_rihs01(t.msgtype),
                    offered_qos_profiles=parse_qos(t.qos_yaml) if t.qos_yaml else [],
                )
            for tid, stamp, data in sorted(messages, key=lambda m: m[1]):
                writer.write(conns[tid], stamp, bytes(data))
        src.rename(damaged)
        moved = []
        try:  # renames within one folder: no space needed
            for f in tmp.iterdir():
                f.rename(bag / f.name)
                moved.append(bag / f.name)
        except OSError:
            for f in moved:
                f.rename(tmp / f.name)
            damaged.rename(src)
            raise
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return {
        "status": "recovered",
        "messages": len(messages),
        "topics": len(topics),
        "damaged": str(damaged),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("bag", help="bag folder")
    args = ap.parse_args(argv)
    try:
        out = recover(args.bag)
    except (OSError, sqlite3.Error) as exc:  # e.g. the disk that filled up is still full
        print(
            f"bag_recover: cannot repair {args.bag}: {getattr(exc, 'strerror', None) or exc} "
            f"(the bag is left as "
            f"it was; copy it to a disk with space and run bag_recover there)",
            file=sys.stderr,
        )
        return 2
    if out["status"] == "intact":
        print(f"{args.bag}: metadata.yaml present, nothing to recover")
    else:
        print(
            f"{args.bag}: recovered {out['messages']} messages on {out['topics']} topics "
            f"(damaged file kept as {out['damaged']})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
