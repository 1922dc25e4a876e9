"""Simulator backend: the projector and the camera are the sim_camera node, over topics.

`SimRig.show(pattern)` sends a pattern request (through the `send_request` callable the
node gives, which publishes slvs_msgs/PatternRequest on 'projector/pattern'); sim_camera
renders the pattern on the simulated pipe and answers with a sensor_msgs/Image on
'camera/image_raw' whose header.stamp equals the request's. The node hands every image to
`SimRig.on_image`, and `grab` returns the one whose stamp matches the last request; answers
to earlier requests (a late frame of a retried attempt) are dropped. `set_exposure` sets
`exposure_s`, which the node puts into every following request (0: sim_camera's nominal
exposure); sim_camera scales the light by it.

With `sequence=True` (what the trigger_driver uses) the rig runs a sequence as a
hardware-triggered projector and camera do: the first `show` of a sequence requests that
pattern and every later one of the open pattern set at once, so sim_camera renders and
sends them back to back at its frame rate, and each `grab` takes the image of its own
request as it comes; a frame request and answer per frame in turn had cost a round trip
per frame (0.8-1.3 s for 20 frames in the servo cycle where the camera takes 0.33 s, issue
15). A retried frame (after a timeout) is requested again on its own; a new sequence
(`begin`), a new exposure or `close` forgets what was requested ahead.

No ROS here: the node converts messages to (stamp_ns, array) and back.
"""

import threading

from slvs_phase.acquisition.base import (
    BadFrame, check_image, CLOCK_CAMERA, DeviceError, Frame, FrameSource, FrameTimeout,
    Projector)


class SimRig(Projector, FrameSource):
    """Projector and frame source backed by the simulated camera.

    Parameters
    ----------
    send_request : callable
        send_request(stamp_ns, sequence_id, index, count, pattern, pattern_set): publish
        one PatternRequest with header.stamp = stamp_ns.
    now_ns : callable
        Current time of the node's clock, integer ns; request stamps are made strictly
        increasing from it.
    sequence : bool
        Request a sequence's patterns all at its first `show` (module docstring).
    """

    def __init__(self, send_request, now_ns, sequence=False):
        self._send = send_request
        self._now_ns = now_ns
        self._sequence_mode = bool(sequence)
        self._cv = threading.Condition()
        self._expected = None     # stamp of the request whose image is awaited
        self._current = None      # stamp of the pattern shown last (the frame's stamp)
        self._image = None
        self._error = None
        self._ahead = {}          # pattern index -> stamp of its request (sequence mode)
        self._arrived = {}        # stamp -> (image, error) of a request made ahead
        self._last_stamp = 0
        self._sequence = (0, 0)
        self._pattern_set = None
        self._open = False
        self.dropped = 0
        #: exposure of the following requests, s; 0: the simulated camera's nominal one
        self.exposure_s = 0.0

    def open(self, pattern_set=None):  # noqa: A003 (the backend interface)
        if pattern_set is not None:
            self._pattern_set = pattern_set
        self._open = True

    def begin(self, sequence_id, count):
        self._sequence = (sequence_id, count)
        self._forget_ahead()

    def _forget_ahead(self):
        with self._cv:
            self._ahead.clear()
            self._arrived.clear()

    def set_exposure(self, exposure_s):
        exposure_s = float(exposure_s)
        if not (exposure_s > 0 and exposure_s < float('inf')):
            raise DeviceError(f'exposure must be a finite time > 0 s, got {exposure_s!r}')
        if exposure_s != self.exposure_s:
            self._forget_ahead()
        self.exposure_s = exposure_s

    def _next_stamp(self):
        stamp = max(int(self._now_ns()), self._last_stamp + 1)
        self._last_stamp = stamp
        return stamp

    def show(self, pattern):
        if not self._open:
            raise DeviceError('the simulated rig is not open')
        sequence_id, count = self._sequence
        with self._cv:
            stamp = self._ahead.get(pattern.index)
            if stamp is not None:          # requested ahead: its image comes by itself
                self._current = stamp
                self._image, self._error = self._arrived.pop(stamp, (None, None))
                arrived = self._image is not None or self._error is not None
                self._expected = None if arrived else stamp
                return
            stamp = self._next_stamp()
            self._expected = self._current = stamp
            self._image = None
            self._error = None
            ahead = [(p, self._next_stamp()) for p in self._later_patterns(pattern)]
            if self._sequence_mode:
                self._ahead.update({p.index: st for p, st in ahead})
                self._ahead[pattern.index] = stamp
        self._send(stamp, sequence_id, pattern.index, count, pattern, self._pattern_set)
        for p, st in ahead:
            self._send(st, sequence_id, p.index, count, p, self._pattern_set)

    def _later_patterns(self, pattern):
        """The open set's patterns after `pattern`, if this is a sequence's first request."""
        if not self._sequence_mode or self._ahead or self._pattern_set is None:
            return []
        patterns = list(self._pattern_set.patterns())
        for k, p in enumerate(patterns):
            if p == pattern:
                return patterns[k + 1:]
        return []

    def on_image(self, stamp_ns, image=None, error=None):
        """Deliver a camera image (call from the subscription callback).

        Parameters
        ----------
        stamp_ns : int
            header.stamp of the Image, ns.
        image : numpy.ndarray, optional
            The decoded image, (rows, columns) uint8/uint16.
        error : str, optional
            Why the message could not be decoded (bad encoding, truncated data); the
            waiting grab then fails with BadFrame naming it.

        Returns
        -------
        bool
            True when the image answered the pending request, False when dropped.
        """
        stamp_ns = int(stamp_ns)
        with self._cv:
            if self._expected is not None and stamp_ns == self._expected:
                self._image, self._error = image, error
                self._expected = None
                self._cv.notify_all()
                return True
            if stamp_ns in self._ahead.values() and stamp_ns not in self._arrived:
                self._arrived[stamp_ns] = (image, error)
                return True
            self.dropped += 1
            return False

    def grab(self, timeout):
        with self._cv:
            stamp = self._current
            got = self._cv.wait_for(lambda: self._image is not None or self._error is not None,
                                    timeout)
            # a request answers one grab: a retry asks for its frame again, on its own
            for index, st in list(self._ahead.items()):
                if st == stamp:
                    del self._ahead[index]
            if not got:
                self._expected = None
                raise FrameTimeout(f'no image from the simulated camera on camera/image_raw '
                                   f'within {timeout:.3g} s of the pattern request '
                                   f'(stamp {stamp} ns)')
            image, error = self._image, self._error
            self._image = self._error = None
        if error is not None:
            raise BadFrame(f'the simulated camera sent an unusable image: {error}')
        return Frame(check_image(image), stamp, CLOCK_CAMERA)

    def close(self):
        self._open = False
        with self._cv:
            self._expected = None
            self._ahead.clear()
            self._arrived.clear()
            self._cv.notify_all()
