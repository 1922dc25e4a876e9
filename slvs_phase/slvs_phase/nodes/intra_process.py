"""Intra-process delivery of large arrays between nodes composed in one process.

rclpy has no intra-process transport: a phase map published to a node in the same process
is still converted into a message, handed through the middleware and converted back
(~10 ms for a 1280 x 1024 32FC1 map, ~40 ms at 2560 x 2048 here, with the GIL held). When
the graph is composed (`slvs_bringup` Supervisor with composed=True), the phase_decoder
hands its numpy map straight to every feature_extractor of the same rclpy Context instead,
as rclcpp's intra-process communication does with unique pointers, and publishes on the
middleware only for subscribers elsewhere (a bag recorder, an echo, a node in another
process).

A local subscriber keeps its middleware subscription too (so maps from other processes or
a bag still reach it) and registers here with `also_middleware=True`; publishers subtract
those from the middleware's subscription count, and the subscriber drops the middleware
copy of a map it already had locally (`SeenStamps`).

Delivered objects are shared, not copied: publishers hand over arrays they no longer
write, subscribers must not write them.
"""

from collections import deque
from dataclasses import dataclass
import itertools
import threading
from typing import Optional

import numpy as np

_lock = threading.Lock()
_subscribers = {}          # (id(context), topic) -> {token: (callback, also_middleware, tag)}
_tokens = itertools.count(1)


@dataclass(frozen=True)
class LocalImage:
    """One image handed over in-process.

    Attributes
    ----------
    stamp_ns : int
        Header stamp, ns since the epoch (ROS time of the data).
    frame_id : str
        Header frame_id.
    data : ndarray, (H, W)
        The image (read-only for the receiver).
    modulation : ndarray (H, W) or None
        A companion image of the same pixels (the phase_decoder's modulation B', DN, beside
        its phase map), so that a local receiver needs no second topic; read-only too.
    crop : slvs_phase.roi.Crop or None
        The part of the full image `data` is (the phase_decoder's region of interest on
        phase/roi/map); None: the full image.
    """

    stamp_ns: int
    frame_id: str
    data: np.ndarray
    modulation: Optional[np.ndarray] = None
    crop: Optional[object] = None


class Subscription:
    """Handle of a local subscription; `close()` removes it."""

    def __init__(self, key, token):
        self._key = key
        self._token = token

    def close(self):
        with _lock:
            subs = _subscribers.get(self._key)
            if subs is not None:
                subs.pop(self._token, None)
                if not subs:
                    del _subscribers[self._key]


def subscribe(context, topic, callback, also_middleware=True, tag=''):
    """Receive what publishers of the same `context` deliver on `topic` (fully resolved).

    `callback(item)` runs on the publisher's thread: keep it short (e.g. enqueue). `tag`
    marks a kind of subscriber a publisher may count apart (`local_count`; the
    feature_extractor tags 'roi' when it takes its maps from the ROI route).
    """
    if not callable(callback):
        raise TypeError('callback must be callable')
    key = (id(context), str(topic))
    token = next(_tokens)
    with _lock:
        _subscribers.setdefault(key, {})[token] = (callback, bool(also_middleware), str(tag))
    return Subscription(key, token)


def local_count(context, topic, tag=None):
    """(local subscribers, of which also on the middleware) of `topic` in `context`.

    With `tag`, only the subscribers registered with that tag are counted.
    """
    with _lock:
        subs = [v for v in _subscribers.get((id(context), str(topic)), {}).values()
                if tag is None or v[2] == tag]
        return len(subs), sum(1 for _, mw, _ in subs if mw)


def deliver(context, topic, item):
    """Hand `item` to every local subscriber of `topic` in `context`; returns their count.

    A callback that raises does not stop delivery to the others (its error is returned in
    the second element: a list of exceptions).
    """
    with _lock:
        callbacks = [cb for cb, _, _ in _subscribers.get((id(context), str(topic)), {}).values()]
    errors = []
    for cb in callbacks:
        try:
            cb(item)
        except Exception as exc:  # noqa: B902 - one subscriber's bug must not stop the rest
            errors.append(exc)
    return len(callbacks), errors


def middleware_subscribers(publisher, context):
    """Subscribers of `publisher`'s topic that only the middleware reaches (not local ones)."""
    _, local_mw = local_count(context, publisher.topic_name)
    return max(0, publisher.get_subscription_count() - local_mw)


class SeenStamps:
    """The last few (stamp_ns, frame_id) received locally, to drop their middleware twins."""

    def __init__(self, size=8):
        self._seen = deque(maxlen=size)
        self._lock = threading.Lock()

    def add(self, stamp_ns, frame_id):
        with self._lock:
            self._seen.append((int(stamp_ns), str(frame_id)))

    def take(self, stamp_ns, frame_id):
        """True (and forget it) if this stamp was received locally."""
        key = (int(stamp_ns), str(frame_id))
        with self._lock:
            if key in self._seen:
                self._seen.remove(key)
                return True
            return False
