"""Simulator backend: the projector and the camera are the sim_camera node, over topics.

`SimRig.show(pattern)` sends a pattern request (through the `send_request` callable the
node gives, which publishes slvs_msgs/PatternRequest on 'projector/pattern'); sim_camera
renders the pattern on the simulated pipe and answers with a sensor_msgs/Image on
'camera/image_raw' whose header.stamp equals the request's. The node hands every image to
`SimRig.on_image`, and `grab` returns the one whose stamp matches the last request; answers
to earlier requests (a late frame of a retried attempt) are dropped. `set_exposure` sets
`exposure_s`, which the node puts into every following request (0: sim_camera's nominal
exposure); sim_camera scales the light by it.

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
    """

    def __init__(self, send_request, now_ns):
        self._send = send_request
        self._now_ns = now_ns
        self._cv = threading.Condition()
        self._expected = None
        self._image = None
        self._error = None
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

    def set_exposure(self, exposure_s):
        exposure_s = float(exposure_s)
        if not (exposure_s > 0 and exposure_s < float('inf')):
            raise DeviceError(f'exposure must be a finite time > 0 s, got {exposure_s!r}')
        self.exposure_s = exposure_s

    def show(self, pattern):
        if not self._open:
            raise DeviceError('the simulated rig is not open')
        stamp = max(int(self._now_ns()), self._last_stamp + 1)
        self._last_stamp = stamp
        with self._cv:
            self._expected = stamp
            self._image = None
            self._error = None
        sequence_id, count = self._sequence
        self._send(stamp, sequence_id, pattern.index, count, pattern, self._pattern_set)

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
        with self._cv:
            if self._expected is None or int(stamp_ns) != self._expected:
                self.dropped += 1
                return False
            self._image, self._error = image, error
            self._expected = None
            self._cv.notify_all()
            return True

    def grab(self, timeout):
        with self._cv:
            stamp = self._last_stamp
            got = self._cv.wait_for(lambda: self._image is not None or self._error is not None,
                                    timeout)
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
            self._cv.notify_all()
