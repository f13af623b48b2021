"""ROS 2 bags (sqlite3 or mcap) read with rosbags: opening one, and finding its PointCloud2 topic. Used by
`lpr replay` (lpr_ros) and by the bag data source (lpr_core.datasets.bag); rosbags needs no ROS install."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection
from rosbags.typesys import Stores, get_typestore

from lpr_core.errors import LprError

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"


class BagError(LprError):
    """A bag that cannot be opened or has no usable PointCloud2 topic."""


@contextmanager
def open_bag(bag: str | Path) -> Iterator[AnyReader]:
    """An open rosbags AnyReader (ROS 2 Jazzy types for bags without stored definitions); BagError if unreadable."""
    bag = Path(bag)
    if not bag.exists():
        raise BagError(f"bag {bag} does not exist")
    reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY))
    try:
        reader.open()
    except Exception as exc:  # rosbags raises several unrelated types for unreadable bags
        raise BagError(f"cannot open bag {bag}: {exc}") from exc
    try:
        yield reader
    finally:
        reader.close()


def points_connection(connections: Iterable[Connection], topic: str | None, bag: Path) -> Connection:
    """The PointCloud2 connection to read: `topic`, or the bag's only PointCloud2 topic; BagError otherwise."""
    clouds = [c for c in connections if c.msgtype == POINTCLOUD2]
    if topic is not None:
        named = [c for c in connections if c.topic == topic]
        if not named:
            raise BagError(f"bag {bag} has no topic {topic}; PointCloud2 topics: {', '.join(c.topic for c in clouds) or 'none'}")
        if named[0].msgtype != POINTCLOUD2:
            raise BagError(f"topic {topic} in {bag} carries {named[0].msgtype}, not {POINTCLOUD2}")
        return named[0]
    if not clouds:
        raise BagError(f"bag {bag} has no {POINTCLOUD2} topic")
    if len({c.topic for c in clouds}) > 1:
        raise BagError(f"bag {bag} has several PointCloud2 topics ({', '.join(sorted({c.topic for c in clouds}))}): "
                       "choose one with --topic")
    return clouds[0]


