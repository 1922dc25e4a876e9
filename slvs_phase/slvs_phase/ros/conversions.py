"""Messages <-> numpy: images, stamps, poses and transforms, twists, features.

The one home of every conversion the nodes do (STYLE.md: like sensor_msgs_py). Images are
viewed without a copy where the buffer allows (`image_to_array`) and built with one copy
(`array_to_image`); stamps are validated (`stamp_to_ns` refuses negative seconds and
nanosec >= 1e9); poses are 4 x 4 float64 homogeneous matrices (m), quaternions ROS's
[qx, qy, qz, qw]; twists are (6,) [v (m/s), omega (rad/s)]; features are (5,) float64
[x_o, y_s, z_o, u, w] (docs/CONVENTIONS.md).

The `*_fields` image functions take and return plain attributes, so pure code and tests
can use them without messages.
"""

import array

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, Transform, Twist
import numpy as np
from sensor_msgs.msg import CameraInfo, Image
from slvs_msgs.msg import CylinderAxis, SeamCenter, ServoFeatures
from slvs_phase import geometry
from slvs_phase.roi import Crop

NAN = float('nan')
NS_PER_S = 10**9
#: largest stamp a builtin_interfaces/Time can carry (int32 seconds), ns
MAX_STAMP_NS = (2**31 - 1) * NS_PER_S + NS_PER_S - 1

#: encodings SLVS reads and writes, with their dtype and channel count
ENCODINGS = {
    'mono8': (np.uint8, 1),
    'mono16': (np.uint16, 1),
    '32FC1': (np.float32, 1),
    '64FC1': (np.float64, 1),
}


# -- images ----------------------------------------------------------------------------------

def image_fields_to_array(height, width, encoding, is_bigendian, step, data, accept=None):
    """View an Image's data as an array of shape (height, width) (no copy when native).

    Parameters
    ----------
    height, width, encoding, is_bigendian, step, data
        The sensor_msgs/Image fields (`data` any buffer: bytes, array.array, memoryview).
    accept : iterable of str, optional
        Encodings the caller accepts (default: all of `ENCODINGS`).

    Raises
    ------
    ValueError
        Unknown or refused encoding, or data too short for height x step, or a row
        stride too small for the width.
    """
    accept = tuple(ENCODINGS) if accept is None else tuple(accept)
    if encoding not in accept:
        raise ValueError(f'image encoding {encoding!r} is not accepted here; '
                         f'expected one of {", ".join(accept)}')
    dtype, channels = ENCODINGS[encoding]
    dtype = np.dtype(dtype).newbyteorder('>' if is_bigendian else '<')
    row_bytes = width * channels * dtype.itemsize
    if height <= 0 or width <= 0:
        raise ValueError(f'image size {width} x {height} is empty')
    if step < row_bytes:
        raise ValueError(f'image step {step} B is smaller than a row of {width} '
                         f'{encoding} pixels ({row_bytes} B)')
    buf = memoryview(data).cast('B')
    if buf.nbytes < step * height:
        raise ValueError(f'image data is truncated: {buf.nbytes} B for {height} rows of '
                         f'{step} B ({height * step} B expected)')
    rows = np.frombuffer(buf, dtype=np.uint8, count=step * height).reshape(height, step)
    arr = rows[:, :row_bytes].view(dtype).reshape(height, width)
    if not arr.dtype.isnative:
        arr = arr.astype(arr.dtype.newbyteorder('='))
    return arr


def array_to_image_fields(image, encoding=None):
    """The Image fields (height, width, encoding, is_bigendian, step, data) for an array.

    `data` is an array.array('B'): one copy of a C-contiguous array (the message takes it
    without per-element checks).
    """
    a = np.asarray(image)
    if a.ndim != 2:
        raise ValueError(f'expected a 2-D image array, got shape {a.shape}')
    if encoding is None:
        for enc, (dt, _) in ENCODINGS.items():
            if a.dtype == dt:
                encoding = enc
                break
        else:
            raise ValueError(f'no image encoding for dtype {a.dtype}')
    if encoding not in ENCODINGS:
        raise ValueError(f'unknown image encoding {encoding!r}; expected one of '
                         f'{", ".join(ENCODINGS)}')
    dtype, _ = ENCODINGS[encoding]
    a = np.ascontiguousarray(a, dtype=np.dtype(dtype).newbyteorder('<'))
    data = array.array('B')
    data.frombytes(memoryview(a).cast('B'))
    return {'height': a.shape[0], 'width': a.shape[1], 'encoding': encoding,
            'is_bigendian': 0, 'step': a.shape[1] * a.itemsize, 'data': data}


def image_to_array(msg, accept=None):
    """The pixels of a sensor_msgs/Image as an (H, W) array (a view of the message buffer).

    Raises ValueError as `image_fields_to_array`.
    """
    return image_fields_to_array(msg.height, msg.width, msg.encoding, msg.is_bigendian,
                                 msg.step, msg.data, accept=accept)


def array_to_image(image, stamp_ns=None, frame_id='', encoding=None, header=None, msg=None):
    """A sensor_msgs/Image of a 2-D array (mono8 / mono16 / 32FC1 / 64FC1 by dtype).

    Parameters
    ----------
    image : (H, W) ndarray
    stamp_ns : int, optional
        header.stamp in ns since the epoch (validated; see `ns_to_stamp`).
    frame_id : str
    encoding : str, optional
        Force an encoding (the array is converted to its dtype).
    header : std_msgs/Header, optional
        Used as is instead of `stamp_ns` / `frame_id`.
    msg : sensor_msgs/Image, optional
        Filled in place.
    """
    m = Image() if msg is None else msg
    if header is not None:
        m.header = header
    else:
        if stamp_ns is not None:
            ns_to_stamp(stamp_ns, m.header.stamp)
        m.header.frame_id = frame_id
    f = array_to_image_fields(image, encoding)
    m.height, m.width, m.encoding = f['height'], f['width'], f['encoding']
    m.is_bigendian, m.step, m.data = f['is_bigendian'], f['step'], f['data']
    return m


# -- crops (regions of interest) -------------------------------------------------------------

def crop_to_camera_info(crop, stamp_ns=None, frame_id='', msg=None):
    """A sensor_msgs/CameraInfo describing `crop` (slvs_phase.roi.Crop), REP 104 style.

    width / height are the full image's, `roi` the crop (x_offset, y_offset, width,
    height; all zero when the crop is the whole image, as REP 104 has it), binning 0;
    the calibration fields stay empty (K all zero: the sender holds no calibration, the
    receiver applies the roi to its own full-frame intrinsics).
    """
    m = CameraInfo() if msg is None else msg
    if stamp_ns is not None:
        ns_to_stamp(stamp_ns, m.header.stamp)
    m.header.frame_id = frame_id
    m.width, m.height = int(crop.full_width), int(crop.full_height)
    r = m.roi
    if crop.is_full:
        r.x_offset = r.y_offset = r.width = r.height = 0
    else:
        r.x_offset, r.y_offset = int(crop.x_offset), int(crop.y_offset)
        r.width, r.height = int(crop.width), int(crop.height)
    r.do_rectify = False
    return m


def camera_info_to_crop(msg):
    """The slvs_phase.roi.Crop a CameraInfo's width, height and roi describe.

    An all-zero roi is the full image. Raises ValueError (TypeError) when the roi does not
    lie inside the image or the image is empty.
    """
    W, H, r = int(msg.width), int(msg.height), msg.roi
    if r.width == 0 and r.height == 0 and r.x_offset == 0 and r.y_offset == 0:
        return Crop.full(W, H)
    return Crop(int(r.x_offset), int(r.y_offset), int(r.width), int(r.height), W, H)


# -- stamps ----------------------------------------------------------------------------------

def stamp_to_ns(stamp, what='stamp'):
    """builtin_interfaces/Time -> int ns since the epoch; ValueError if malformed.

    Refused: negative seconds and nanosec >= 1e9 (a Time never carries those when it was
    made by rclpy; a sender's bug or a fuzzer does).
    """
    sec, nsec = int(stamp.sec), int(stamp.nanosec)
    if sec < 0:
        raise ValueError(f'{what} has negative seconds ({sec} s)')
    if not 0 <= nsec < NS_PER_S:
        raise ValueError(f'{what} has nanosec {nsec} outside [0, 1e9)')
    return sec * NS_PER_S + nsec


def ns_to_stamp(ns, msg=None):
    """Convert ns since the epoch (int) to a builtin_interfaces/Time (filled when given).

    ValueError for a negative value or one beyond the int32 seconds of a Time.
    """
    ns = int(ns)
    if not 0 <= ns <= MAX_STAMP_NS:
        raise ValueError(f'stamp {ns} ns is outside what a builtin_interfaces/Time holds '
                         f'(0 .. {MAX_STAMP_NS} ns)')
    msg = Time() if msg is None else msg
    msg.sec, msg.nanosec = divmod(ns, NS_PER_S)
    return msg


# -- poses and transforms --------------------------------------------------------------------

def vector_to_matrix(values, what='pose'):
    """A 4 x 4 pose from [x, y, z, qx, qy, qz, qw] (m); ValueError if malformed.

    The quaternion is normalised; it must not be zero (slvs_phase.geometry.pose_from_vector).
    """
    return geometry.pose_from_vector(values, what)


def matrix_to_vector(T):
    """[x, y, z, qx, qy, qz, qw] (m, qw >= 0) of a 4 x 4 pose, as a list of float."""
    return [float(v) for v in geometry.pose_to_vector(T)]


def pose_to_matrix(pose, what='pose'):
    """geometry_msgs/Pose -> 4 x 4; ValueError if not finite or a zero quaternion."""
    p, o = pose.position, pose.orientation
    return vector_to_matrix([p.x, p.y, p.z, o.x, o.y, o.z, o.w], what)


def matrix_to_pose(T, msg=None):
    """4 x 4 -> geometry_msgs/Pose (filled in place when given)."""
    msg = Pose() if msg is None else msg
    v = matrix_to_vector(T)
    msg.position.x, msg.position.y, msg.position.z = v[:3]
    o = msg.orientation
    o.x, o.y, o.z, o.w = v[3:]
    return msg


def transform_to_matrix(transform, what='transform'):
    """geometry_msgs/Transform -> 4 x 4; ValueError if malformed."""
    t, r = transform.translation, transform.rotation
    return vector_to_matrix([t.x, t.y, t.z, r.x, r.y, r.z, r.w], what)


def matrix_to_transform(T, msg=None):
    """4 x 4 -> geometry_msgs/Transform (filled in place when given)."""
    msg = Transform() if msg is None else msg
    v = matrix_to_vector(T)
    msg.translation.x, msg.translation.y, msg.translation.z = v[:3]
    r = msg.rotation
    r.x, r.y, r.z, r.w = v[3:]
    return msg


# -- twists ----------------------------------------------------------------------------------

def twist_to_array(msg):
    """geometry_msgs/Twist -> (6,) float64 [v_x, v_y, v_z, omega_x, omega_y, omega_z].

    Not validated: see `slvs_servo.control.as_twist` / the consumers' bounds.
    """
    return np.array([msg.linear.x, msg.linear.y, msg.linear.z,
                     msg.angular.x, msg.angular.y, msg.angular.z], dtype=np.float64)


def array_to_twist(twist, msg=None):
    """(6,) [v (m/s), omega (rad/s)] -> geometry_msgs/Twist (filled in place when given)."""
    t = np.asarray(twist, dtype=np.float64).reshape(-1)
    if t.shape != (6,):
        raise ValueError(f'a twist has 6 components, got {t.shape[0]}')
    msg = Twist() if msg is None else msg
    msg.linear.x, msg.linear.y, msg.linear.z = (float(v) for v in t[:3])
    msg.angular.x, msg.angular.y, msg.angular.z = (float(v) for v in t[3:])
    return msg


# -- features --------------------------------------------------------------------------------

def features_to_array(msg):
    """slvs_msgs/ServoFeatures -> (5,) float64 [x_o, y_s, z_o, u, w] (not validated)."""
    return np.array([msg.x_o, msg.y_s, msg.z_o, msg.u, msg.w], dtype=np.float64)


def array_to_features(s, header=None, valid=True, reason='', axis_stamp=None,
                      seam_stamp=None, msg=None):
    """A slvs_msgs/ServoFeatures of s = [x_o, y_s, z_o, u, w] (NaN when not `valid`).

    axis_stamp / seam_stamp default to header.stamp.
    """
    m = ServoFeatures() if msg is None else msg
    if header is not None:
        m.header = header
    s = np.full(5, np.nan) if not valid or s is None else np.asarray(s, np.float64)
    if s.shape != (5,):
        raise ValueError(f'servo features have 5 components, got shape {s.shape}')
    m.x_o, m.y_s, m.z_o, m.u, m.w = (float(v) for v in s)
    m.valid, m.reason = bool(valid), str(reason)
    m.axis_stamp = m.header.stamp if axis_stamp is None else axis_stamp
    m.seam_stamp = m.header.stamp if seam_stamp is None else seam_stamp
    return m


def _point(p):
    if p is None:
        return Point(x=NAN, y=NAN, z=NAN)
    return Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def point_to_array(p):
    """geometry_msgs/Point -> (3,) float64."""
    return np.array([p.x, p.y, p.z], dtype=np.float64)


def cylinder_axis_msg(header, method, valid, reason='', point=None, u=NAN, w=NAN, radius=NAN,
                      fit_residual=NAN, points_used=0):
    """A slvs_msgs/CylinderAxis; `point` (3,) m in the camera frame, NaN fields if invalid."""
    m = CylinderAxis()
    m.header = header
    m.method, m.valid, m.reason = str(method), bool(valid), str(reason)
    if valid:
        m.point = _point(point)
        m.u, m.w, m.radius = float(u), float(w), float(radius)
        m.fit_residual, m.points_used = float(fit_residual), int(points_used)
    else:
        m.point = _point(None)
        m.u = m.w = m.radius = m.fit_residual = NAN
    return m


def axis_to_array(msg):
    """slvs_msgs/CylinderAxis -> (4,) [x_o, z_o, u, w] (the axis part of the features)."""
    return np.array([msg.point.x, msg.point.z, msg.u, msg.w], dtype=np.float64)


def seam_center_msg(header, valid, reason='', point=None, width=NAN, points_used=0):
    """A slvs_msgs/SeamCenter; `point` (3,) m in the camera frame, NaN if invalid."""
    m = SeamCenter()
    m.header = header
    m.valid = bool(valid)
    m.reason = '' if valid else str(reason)
    if valid:
        m.point = _point(point)
        m.width, m.points_used = float(width), int(points_used)
    else:
        m.point = _point(None)
        m.width = NAN
    return m


def seam_to_array(msg):
    """slvs_msgs/SeamCenter -> (3,) seam centre, m."""
    return point_to_array(msg.point)
