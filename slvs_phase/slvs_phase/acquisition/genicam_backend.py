"""GenICam camera backend through harvesters and a GenTL producer (.cti).

Finding the producer: the `genicam.cti` parameter names the .cti file of the camera
vendor's GenTL producer (for the JAI GO-5000M-USB: JAI's or any USB3 Vision producer); when
it is empty, the .cti files of the directories in GENICAM_GENTL64_PATH are used. For tests,
the `genicam` wheel ships a simulator producer, `viky.cti`, next to its Python package
(`<site-packages>/genicam/viky.cti`; `simulator_cti_path()` returns it): three 400 x 400
devices (serials '0', '1', '2'), Mono8 or RGBa8, free-running at 20 fps, no trigger node
and no timestamps.

Triggering (`trigger_mode`):
- 'off': the camera streams; `trigger()` drops the frames already buffered, and `grab`
  also skips `skip_frames` frames (their exposure may have begun before the pattern was
  up), then returns the next one.
- 'software': TriggerMode On, TriggerSource Software; `trigger()` flushes and executes
  TriggerSoftware.
- 'hardware': TriggerMode On on `trigger_selector` (FrameStart) from `trigger_source`
  (e.g. Line0, wired to the LightCrafter's TRIG_OUT_1) with `trigger_activation`;
  `trigger()` flushes stale frames like 'off'.

Stamps: the buffer's device timestamp when the camera gives one; `timestamps='aligned'`
(default) shifts the device clock onto the host's (time.time_ns) by the smallest
host-minus-device difference seen so far (the least delayed frame), so stamps keep the
camera's precision and are comparable with ROS time; 'camera' keeps the raw device clock.
Without device timestamps the host arrival time is used (Frame.clock = 'host').
"""

import glob
import os
import time

import numpy as np

from slvs_phase.acquisition.base import (
    BadFrame, CLOCK_CAMERA, CLOCK_HOST, DeviceError, Frame, FrameSource, FrameTimeout)

TRIGGER_MODES = ('off', 'software', 'hardware')


def simulator_cti_path():
    """Path of the simulator producer shipped by the `genicam` wheel, or None."""
    try:
        import genicam
    except ImportError:
        return None
    path = os.path.join(os.path.dirname(genicam.__file__), 'viky.cti')
    return path if os.path.isfile(path) else None


def producers_from_environment():
    """The .cti files of the directories listed in GENICAM_GENTL64_PATH."""
    out = []
    for d in os.environ.get('GENICAM_GENTL64_PATH', '').split(os.pathsep):
        if d:
            out += sorted(glob.glob(os.path.join(d, '*.cti')))
    return out


def _parse_feature(text):
    if not isinstance(text, str) or '=' not in text:
        raise ValueError(f"a GenICam feature must be written 'Name=value', got {text!r}")
    name, value = (s.strip() for s in text.split('=', 1))
    if not name:
        raise ValueError(f'a GenICam feature needs a name: {text!r}')
    return name, value


def _info(info, key):
    """A device-info field, or None where the producer does not support it."""
    try:
        return getattr(info, key)
    except Exception:
        return None


def _convert(value, current):
    if isinstance(current, bool):
        if value.lower() not in ('true', 'false', '1', '0'):
            raise ValueError(f'{value!r} is not a boolean')
        return value.lower() in ('true', '1')
    if isinstance(current, int):
        return int(value, 0)
    if isinstance(current, float):
        return float(value)
    return value


class GenICamCamera(FrameSource):
    """A GenICam camera through harvesters.

    Parameters
    ----------
    cti_path : str
        GenTL producer file; '' = GENICAM_GENTL64_PATH.
    device : str
        Serial number, device id, user-defined name or model; '' = the first device.
    pixel_format : str
        'Mono8', 'Mono10', 'Mono12' or 'Mono16' (the last three arrive as uint16); '' =
        leave as configured.
    trigger_mode, trigger_source, trigger_selector, trigger_activation : str
        See the module docstring.
    trigger_delay_s : float
        TriggerDelay, s (0 = leave).
    exposure_time_s : float
        ExposureTime, s (0 = leave).
    features : sequence of str
        Further 'Name=value' settings, applied last, in order.
    skip_frames : int
        Frames dropped after each trigger in streaming modes.
    timestamps : {'aligned', 'camera'}
    """

    def __init__(self, cti_path='', device='', pixel_format='Mono8', trigger_mode='off',
                 trigger_source='Line0', trigger_selector='FrameStart',
                 trigger_activation='RisingEdge', trigger_delay_s=0.0, exposure_time_s=0.0,
                 features=(), skip_frames=0, timestamps='aligned'):
        if trigger_mode not in TRIGGER_MODES:
            raise ValueError(f'trigger_mode must be one of {", ".join(TRIGGER_MODES)}, '
                             f'got {trigger_mode!r}')
        if timestamps not in ('aligned', 'camera'):
            raise ValueError(f"timestamps must be 'aligned' or 'camera', got {timestamps!r}")
        if skip_frames < 0:
            raise ValueError(f'skip_frames must be >= 0, got {skip_frames}')
        self.features = [_parse_feature(f) for f in features]
        self.cti_path = cti_path
        self.device = device
        self.pixel_format = pixel_format
        self.trigger_mode = trigger_mode
        self.trigger_source = trigger_source
        self.trigger_selector = trigger_selector
        self.trigger_activation = trigger_activation
        self.trigger_delay_s = float(trigger_delay_s)
        self.exposure_time_s = float(exposure_time_s)
        self.skip_frames = int(skip_frames)
        self.timestamps = timestamps
        self._h = None
        self._ia = None
        self._offset_ns = None
        self.name = device or 'first device'

    # -- open / configure -------------------------------------------------------------

    def open(self):  # noqa: A003 (the backend interface)
        try:
            from harvesters.core import Harvester
        except ImportError as exc:
            raise DeviceError('the GenICam backend needs the harvesters and genicam packages '
                              '(pip install harvesters genicam)') from exc
        ctis = [self.cti_path] if self.cti_path else producers_from_environment()
        if not ctis:
            raise DeviceError('no GenTL producer: set the genicam.cti parameter to the '
                              "camera vendor's .cti file (or GENICAM_GENTL64_PATH)")
        for cti in ctis:
            if not os.path.isfile(cti):
                raise DeviceError(f'GenTL producer {cti} does not exist')
        self._h = Harvester()
        try:
            for cti in ctis:
                self._h.add_file(cti)
            self._h.update()
            infos = self._h.device_info_list
            if not infos:
                raise DeviceError(f'no camera found by the GenTL producer(s) {", ".join(ctis)}')
            index = self._select(infos)
            self._ia = self._h.create(index)
            self.name = f'{_info(infos[index], "model")} #{_info(infos[index], "serial_number")}'
            self._configure(self._ia.remote_device.node_map)
            self._ia.start()
        except DeviceError:
            self.close()
            raise
        except Exception as exc:
            self.close()
            raise DeviceError(f'opening the GenICam camera failed: {type(exc).__name__}: '
                              f'{exc}') from exc
        self._offset_ns = None

    def _select(self, infos):
        if not self.device:
            return 0
        for i, info in enumerate(infos):
            keys = [_info(info, k) for k in ('serial_number', 'id_', 'user_defined_name', 'model')]
            if self.device in [str(k) for k in keys if k is not None]:
                return i
        found = ', '.join(f'{_info(d, "model")} serial {_info(d, "serial_number")} '
                          f'(id {_info(d, "id_")})' for d in infos)
        raise DeviceError(f'no camera {self.device!r}; found: {found}')

    def _set(self, nm, name, value, what=None):
        if not nm.has_node(name):
            raise DeviceError(f'camera {self.name} has no GenICam feature {name}'
                              f'{" (" + what + ")" if what else ""}')
        node = nm.get_node(name)
        try:
            node.value = value
        except Exception as exc:
            choices = getattr(node, 'symbolics', None)
            hint = f'; it accepts {", ".join(choices)}' if choices else ''
            raise DeviceError(f'camera {self.name} refused {name} = {value!r}{hint} '
                              f'({type(exc).__name__})') from exc

    def _configure(self, nm):
        if self.pixel_format:
            self._set(nm, 'PixelFormat', self.pixel_format)
        if self.trigger_mode == 'off':
            if nm.has_node('TriggerMode'):
                if nm.has_node('TriggerSelector'):
                    self._set(nm, 'TriggerSelector', self.trigger_selector)
                self._set(nm, 'TriggerMode', 'Off')
        else:
            need = 'needed for genicam.trigger_mode ' + self.trigger_mode
            if not nm.has_node('TriggerMode'):
                raise DeviceError(f'camera {self.name} has no TriggerMode feature ({need}); '
                                  f"use trigger_mode 'off'")
            if nm.has_node('TriggerSelector'):
                self._set(nm, 'TriggerSelector', self.trigger_selector)
            self._set(nm, 'TriggerMode', 'On', need)
            if self.trigger_mode == 'software':
                self._set(nm, 'TriggerSource', 'Software', need)
            else:
                self._set(nm, 'TriggerSource', self.trigger_source, need)
                if nm.has_node('TriggerActivation'):
                    self._set(nm, 'TriggerActivation', self.trigger_activation)
            if self.trigger_delay_s > 0:
                self._set(nm, 'TriggerDelay', self.trigger_delay_s * 1e6, 'us')
        if self.exposure_time_s > 0:
            self._set_exposure(nm, self.exposure_time_s)
        for name, text in self.features:
            if not nm.has_node(name):
                raise DeviceError(f'camera {self.name} has no GenICam feature {name}')
            try:
                value = _convert(text, nm.get_node(name).value)
            except ValueError as exc:
                raise DeviceError(f'GenICam feature {name}: {exc}') from exc
            self._set(nm, name, value)

    def _set_exposure(self, nm, exposure_s):
        name = 'ExposureTime' if nm.has_node('ExposureTime') else 'ExposureTimeAbs'
        self._set(nm, name, exposure_s * 1e6, 'us')

    def set_exposure(self, exposure_s):
        """Set the ExposureTime of the following frames, s (exposure control, HDR brackets)."""
        if self._ia is None:
            raise DeviceError('the GenICam camera is not open')
        self._set_exposure(self._ia.remote_device.node_map, float(exposure_s))
        # frames exposed before the change must not answer the next trigger
        self._flush()

    @property
    def node_map(self):
        """The remote device's node map (after `open`), for features not covered here."""
        return None if self._ia is None else self._ia.remote_device.node_map

    # -- acquisition --------------------------------------------------------------------

    def _flush(self):
        while True:
            buf = self._ia.try_fetch(timeout=1e-3)
            if buf is None:
                return
            buf.queue()

    def trigger(self):
        if self._ia is None:
            raise DeviceError('the GenICam camera is not open')
        try:
            self._flush()
            if self.trigger_mode == 'software':
                self._ia.remote_device.node_map.TriggerSoftware.execute()
        except Exception as exc:
            raise DeviceError(f'triggering camera {self.name} failed: {exc}') from exc

    def grab(self, timeout):
        if self._ia is None:
            raise DeviceError('the GenICam camera is not open')
        end = time.monotonic() + timeout
        skip = self.skip_frames if self.trigger_mode != 'software' else 0
        for _ in range(skip + 1):
            left = end - time.monotonic()
            buf = None
            if left > 0:
                try:
                    buf = self._ia.try_fetch(timeout=left)
                except Exception as exc:
                    raise DeviceError(f'camera {self.name} failed while fetching: '
                                      f'{type(exc).__name__}: {exc}') from exc
            if buf is None:
                raise FrameTimeout(f'no frame from camera {self.name} within {timeout:.3g} s '
                                   f'(trigger mode {self.trigger_mode})')
            host_ns = time.time_ns()
            try:
                image, cam_ns = self._copy(buf)
            finally:
                buf.queue()
        return self._frame(image, cam_ns, host_ns)

    def _copy(self, buf):
        comps = buf.payload.components
        if not comps:
            raise BadFrame(f'camera {self.name} delivered a buffer without image data')
        c = comps[0]
        fmt = str(c.data_format)
        if not fmt.startswith('Mono'):
            raise BadFrame(f'camera {self.name} delivered {fmt} frames; set '
                           f'genicam.pixel_format to Mono8/Mono10/Mono12/Mono16')
        data = np.asarray(c.data)
        if data.size != c.width * c.height:
            raise BadFrame(f'camera {self.name} delivered {data.size} pixels for a '
                           f'{c.width} x {c.height} frame')
        image = data.reshape(c.height, c.width).copy()
        try:
            cam_ns = int(buf.timestamp_ns)
        except Exception:
            cam_ns = 0
        return image, cam_ns

    def _frame(self, image, cam_ns, host_ns):
        if cam_ns <= 0:
            return Frame(image, host_ns, CLOCK_HOST)
        if self.timestamps == 'camera':
            return Frame(image, cam_ns, CLOCK_CAMERA)
        diff = host_ns - cam_ns
        self._offset_ns = diff if self._offset_ns is None else min(self._offset_ns, diff)
        return Frame(image, cam_ns + self._offset_ns, CLOCK_CAMERA)

    def close(self):
        ia, self._ia = self._ia, None
        h, self._h = self._h, None
        for call in ((ia.stop, ia.destroy) if ia is not None else ()) + \
                ((h.reset,) if h is not None else ()):
            try:
                call()
            except Exception:
                pass
