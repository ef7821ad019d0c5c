"""The recorder node's parameters (one table)."""

from __future__ import annotations

import os
from dataclasses import dataclass

from snn_mh_bag.bag_writer import STORAGES
from snn_mh_core.params import ParamSpec, in_range, one_of, param, param_table, validate

DEFAULT_EXCLUDE = ("/rosout", "/parameter_events")


@dataclass(frozen=True)
class RecorderSettings:
    output_dir: str = param(
        "bag",
        "bag folder to create (must not exist)",
        (lambda v: bool(v.strip()) and not os.path.exists(v), "a path that does not exist"),
    )
    storage: str = param("mcap", "rosbag2 storage: mcap or sqlite3", one_of(sorted(STORAGES)))
    topics: tuple = param(("",), "topics to record (glob patterns); empty = all", kind=list)
    exclude_topics: tuple = param(DEFAULT_EXCLUDE, "topics never recorded (globs)", kind=list)
    record_steps: bool = param(True, "record the high-rate plant/state and policy/action topics")
    flush_period_s: float = param(
        0.5,
        "make the bag durable this often (a SIGKILL loses at most this much)",
        in_range(0.0, 60.0, lo_open=True),
    )
    queue_depth: int = param(1000, "subscription history depth per topic", in_range(1, 1000000))
    drain_period_s: float = param(
        0.005,
        "take the queued step-topic messages this often (their history must hold this much "
        "traffic)",
        in_range(0.0, 1.0, lo_open=True),
    )

    def __post_init__(self):
        validate(self)


PARAMETERS: list[ParamSpec] = param_table(RecorderSettings)
