"""Rig calibration: camera and projector intrinsics, their relative pose, hand-eye, torch TCP.

The file format is YAML whose `camera` and `projector` blocks are CameraInfo-style (the
layout of camera_calibration_parsers: image_width, image_height, camera_name,
camera_matrix, distortion_model, distortion_coefficients), so a calibration from ROS
tools can be pasted in. Poses are blocks {translation: [x, y, z] (m),
rotation: [qx, qy, qz, qw]} and are held in memory as 4 x 4 homogeneous matrices.

Naming: `a_T_b` is the pose of frame b in frame a, i.e. it maps b coordinates to a
coordinates: X_a = a_T_b @ X_b.

- `p_T_c`: camera optical frame in the projector optical frame. The paper's default
  (parallel axes, L = 0.1 m): a camera point (X, Y, Z) is (X + 0.1, Y, Z) in the projector
  frame, so Q = u_p - u_c = L / Z.
- `e_T_c`: camera optical frame in the robot flange (end-effector) frame: the hand-eye.
- `e_T_t`: torch TCP frame in the flange frame (TCP z axis along the torch, pointing out).

Optical frames follow REP 103: z forward, x right, y down.
"""

from dataclasses import dataclass, field

import numpy as np
from slvs_phase.atomic import write_text
from slvs_phase.geometry import make_pose, matrix_to_quaternion, quaternion_to_matrix
import yaml


def pose_from_dict(d, what='pose'):
    """Parse {translation: [x, y, z], rotation: [qx, qy, qz, qw]} (rotation optional)."""
    if not isinstance(d, dict):
        raise ValueError(f'{what}: expected a mapping with translation and rotation, got {d!r}')
    t = np.asarray(d.get('translation', (0.0, 0.0, 0.0)), dtype=np.float64)
    q = np.asarray(d.get('rotation', (0.0, 0.0, 0.0, 1.0)), dtype=np.float64)
    if t.shape != (3,) or q.shape != (4,) or not np.all(np.isfinite(t)) \
            or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
        raise ValueError(f'{what}: translation must be 3 finite numbers (m) and rotation a '
                         f'non-zero quaternion [qx, qy, qz, qw]; got {d!r}')
    return make_pose(quaternion_to_matrix(q), t)


def pose_to_dict(T):
    """Inverse of `pose_from_dict`."""
    q = matrix_to_quaternion(np.asarray(T)[:3, :3])
    return {'translation': [float(v) for v in np.asarray(T)[:3, 3]],
            'rotation': [float(v) for v in q]}


@dataclass
class Intrinsics:
    """Pinhole intrinsics with optional plumb_bob distortion.

    Pixel coordinates (U, V) have pixel centres at integers, (0, 0) the top-left pixel's
    centre (the OpenCV / ROS convention). Normalised coordinates are u = (U - cx) / fx,
    v = (V - cy) / fy.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    name: str = ''

    def __post_init__(self):
        self.dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if not (self.width > 0 and self.height > 0):
            raise ValueError(f'{self.name or "intrinsics"}: image size must be positive, '
                             f'got {self.width} x {self.height}')
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f'{self.name or "intrinsics"}: focal lengths must be positive, '
                             f'got fx={self.fx}, fy={self.fy}')

    @property
    def K(self):
        """The 3 x 3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self):
        return bool(np.any(self.dist != 0.0))

    @classmethod
    def from_camera_info_dict(cls, d, what='camera'):
        """Parse a CameraInfo-style block (camera_calibration_parsers YAML layout)."""
        try:
            K = np.asarray(d['camera_matrix']['data'], dtype=np.float64).reshape(3, 3)
            dist = d.get('distortion_coefficients', {}).get('data', [0.0] * 5)
            return cls(int(d['image_width']), int(d['image_height']),
                       float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                       np.asarray(dist, dtype=np.float64), str(d.get('camera_name', what)))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f'{what}: not a CameraInfo-style block with image_width, '
                             f'image_height and camera_matrix.data (9 numbers): {exc}') from exc

    def to_camera_info_dict(self):
        K = self.K
        P = np.hstack([K, np.zeros((3, 1))])
        return {
            'image_width': int(self.width), 'image_height': int(self.height),
            'camera_name': self.name,
            'camera_matrix': {'rows': 3, 'cols': 3, 'data': [float(v) for v in K.ravel()]},
            'distortion_model': 'plumb_bob',
            'distortion_coefficients': {'rows': 1, 'cols': len(self.dist),
                                        'data': [float(v) for v in self.dist]},
            'rectification_matrix': {'rows': 3, 'cols': 3,
                                     'data': [float(v) for v in np.eye(3).ravel()]},
            'projection_matrix': {'rows': 3, 'cols': 4, 'data': [float(v) for v in P.ravel()]},
        }

    def scaled(self, factor):
        """The intrinsics after binning by `factor` (e.g. 2 for 2 x 2 binning)."""
        f = float(factor)
        return Intrinsics(int(round(self.width / f)), int(round(self.height / f)),
                          self.fx / f, self.fy / f, (self.cx + 0.5) / f - 0.5,
                          (self.cy + 0.5) / f - 0.5, self.dist.copy(), self.name)


def go5000m_16mm():
    """JAI GO-5000M-USB (2560 x 2048, 5 um pixels) with a 16 mm lens: fx = fy = 3200 px."""
    return Intrinsics(2560, 2048, 3200.0, 3200.0, 1279.5, 1023.5, name='go5000m_16mm')


def lightcrafter4500():
    """DLP LightCrafter 4500 (912 x 1140) intrinsics, as mounted on the SLVS rig.

    The diamond array makes rows half as tall as columns are wide, so fy = 2 fx. The
    principal point is shifted (a lens-shifted projector) so that, with parallel axes and
    the projector 0.1 m left of the camera, the projector's central column meets the camera
    axis at the 0.45 m stand-off: cx = 455.5 - fx 0.1 / 0.45. The field then covers the
    camera's whole view of the pipe from 0.3 m to 0.6 m.
    """
    return Intrinsics(912, 1140, 1000.0, 2000.0, 233.0, 569.5, name='lightcrafter4500')


@dataclass
class Rig:
    """The camera-projector rig on the robot flange (see the module docstring for frames)."""

    camera: Intrinsics
    projector: Intrinsics
    p_T_c: np.ndarray
    e_T_c: np.ndarray = field(default_factory=lambda: np.eye(4))
    e_T_t: np.ndarray = field(default_factory=lambda: np.eye(4))
    camera_frame: str = 'camera_optical_frame'
    projector_frame: str = 'projector_optical_frame'

    @property
    def baseline(self):
        """Distance between the camera and projector centres, m."""
        return float(np.linalg.norm(np.linalg.inv(self.p_T_c)[:3, 3]))

    def to_dict(self):
        return {'camera': self.camera.to_camera_info_dict(),
                'projector': self.projector.to_camera_info_dict(),
                'p_T_c': pose_to_dict(self.p_T_c), 'e_T_c': pose_to_dict(self.e_T_c),
                'e_T_t': pose_to_dict(self.e_T_t),
                'camera_frame': self.camera_frame, 'projector_frame': self.projector_frame}

    @classmethod
    def from_dict(cls, d):
        if not isinstance(d, dict) or 'camera' not in d or 'projector' not in d \
                or 'p_T_c' not in d:
            raise ValueError('a rig calibration needs camera, projector and p_T_c blocks')
        return cls(Intrinsics.from_camera_info_dict(d['camera'], 'camera'),
                   Intrinsics.from_camera_info_dict(d['projector'], 'projector'),
                   pose_from_dict(d['p_T_c'], 'p_T_c'),
                   pose_from_dict(d.get('e_T_c', {}), 'e_T_c'),
                   pose_from_dict(d.get('e_T_t', {}), 'e_T_t'),
                   str(d.get('camera_frame', 'camera_optical_frame')),
                   str(d.get('projector_frame', 'projector_optical_frame')))


def default_rig(binning=2):
    """The paper's rig: parallel axes, L = 0.1 m (camera point X -> X + 0.1 in the projector).

    `binning` 2 gives the 1280 x 1024 simulation default, 1 the full 2560 x 2048 sensor.
    The hand-eye places the camera 0.1 m beside the torch axis, looking along it, and the
    torch TCP 0.45 m along the flange z axis (the paper's stand-off).
    """
    cam = go5000m_16mm()
    if binning != 1:
        cam = cam.scaled(binning)
    return Rig(cam, lightcrafter4500(), make_pose(None, (0.1, 0.0, 0.0)),
               e_T_c=make_pose(None, (-0.05, 0.0, 0.0)),
               e_T_t=make_pose(None, (0.0, 0.0, 0.45)))


def read_yaml(path, what):
    """The content of a YAML file; ValueError naming `what` when unreadable or not YAML."""
    try:
        with open(path) as f:
            return yaml.safe_load(f)
    except OSError as exc:
        raise ValueError(f'cannot read {what} {path}: {exc}') from exc
    except yaml.YAMLError as exc:
        raise ValueError(f'{what} {path} is not valid YAML: {exc}') from exc


def load_rig(path):
    """Load a rig calibration YAML file; raises ValueError naming what is wrong."""
    d = read_yaml(path, 'rig calibration')
    try:
        return Rig.from_dict(d)
    except ValueError as exc:
        raise ValueError(f'{path}: {exc}') from exc


def save_rig(rig, path):
    """Write a rig calibration YAML file atomically (slvs_phase.atomic)."""
    write_text(path, yaml.safe_dump(rig.to_dict(), sort_keys=False))


def camera_info_fields(intr, R=None, P=None, frame_id=''):
    """sensor_msgs/CameraInfo fields (lower-case ROS 2 names) for intrinsics.

    R and P default to the identity and K [I | 0].
    """
    R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
    P = np.hstack([intr.K, np.zeros((3, 1))]) if P is None else np.asarray(P, np.float64)
    return {'width': int(intr.width), 'height': int(intr.height),
            'distortion_model': 'plumb_bob', 'd': [float(v) for v in intr.dist],
            'k': [float(v) for v in intr.K.ravel()], 'r': [float(v) for v in R.ravel()],
            'p': [float(v) for v in P.ravel()], 'frame_id': frame_id}


def rig_to_camera_info_fields(rig):
    """The rig as two CameraInfo field dicts: (camera, projector).

    Convention for the projector, "the second camera of a stereo pair": k is the
    projector's intrinsics, r the rotation of p_T_c and p = K_p [R | t] with (R, t) = p_T_c,
    i.e. p projects camera-frame points (homogeneous, m) to projector pixels. Both share
    the camera's frame_id, the frame whose points p takes.
    """
    cam = camera_info_fields(rig.camera, frame_id=rig.camera_frame)
    Rt = rig.p_T_c[:3, :]
    proj = camera_info_fields(rig.projector, R=rig.p_T_c[:3, :3], P=rig.projector.K @ Rt,
                              frame_id=rig.camera_frame)
    return cam, proj


def rig_from_camera_info_fields(cam, proj, e_T_c=None, e_T_t=None):
    """Inverse of `rig_to_camera_info_fields`; raises ValueError on inconsistent input."""
    def intr(d, name):
        try:
            K = np.asarray(d['k'], dtype=np.float64).reshape(3, 3)
            return Intrinsics(int(d['width']), int(d['height']), float(K[0, 0]),
                              float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                              np.asarray(d.get('d') or [0.0] * 5, dtype=np.float64), name)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f'{name} camera_info: needs width, height and a 9-element k; '
                             f'{exc}') from exc
    camera, projector = intr(cam, 'camera'), intr(proj, 'projector')
    P = np.asarray(proj.get('p', ()), dtype=np.float64)
    if P.size != 12 or not np.any(P):
        raise ValueError('projector camera_info: p must hold K_p [R | t] (12 numbers) that '
                         'maps camera-frame points to projector pixels')
    Rt = np.linalg.solve(projector.K, P.reshape(3, 4))
    R, t = Rt[:, :3], Rt[:, 3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
        raise ValueError('projector camera_info: K_p^-1 p is not [R | t] with R a rotation; '
                         'check that p uses the convention of rig_to_camera_info_fields')
    return Rig(camera, projector, make_pose(R, t),
               np.eye(4) if e_T_c is None else e_T_c, np.eye(4) if e_T_t is None else e_T_t,
               camera_frame=str(cam.get('frame_id') or 'camera_optical_frame'))
