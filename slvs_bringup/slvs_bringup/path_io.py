"""Preplanned torch paths: generation, YAML / CSV files, corrected-path output.

A path is an ordered list of torch TCP poses in the pipe frame (docs/CONVENTIONS.md:
origin on the pipe axis at the seam centre, z along the axis), one every few degrees
around the joint. Poses are 4 x 4 matrices `pipe_T_t` (the TCP frame t in the pipe frame,
metres); the TCP z axis points along the torch towards the pipe axis.

File formats (both SI: metres, radians, quaternions [qx, qy, qz, qw]):

- YAML::

    frame: pipe
    world_T_pipe: {translation: [x, y, z], rotation: [qx, qy, qz, qw]}   # optional
    points:
      - {name: p000, angle: 0.0, translation: [x, y, z], rotation: [qx, qy, qz, qw]}

  `world_T_pipe` is where the offline program believes the pipe is (the nominal pose).

- CSV with the header ``name,angle,x,y,z,qx,qy,qz,qw`` (one row per point).

Corrected paths are written in the world (robot base) frame with the same layouts, plus
an ABB RAPID module of robtargets (`slvs_bringup.rapid`).
"""

import csv
import hashlib
import io
import math
import os

import numpy as np
from slvs_phase.atomic import write_text
from slvs_phase.calibration import pose_from_dict, pose_to_dict
from slvs_phase.geometry import matrix_to_quaternion
from slvs_phase.torch_pose import torch_pose_on_pipe
import yaml

CSV_FIELDS = ('name', 'angle', 'x', 'y', 'z', 'qx', 'qy', 'qz', 'qw')


class PathPoint:
    """One preplanned point: a name, the angle about the pipe axis (rad), `pipe_T_t`."""

    __slots__ = ('name', 'angle', 'pipe_T_t')

    def __init__(self, name, angle, pipe_T_t):
        T = np.asarray(pipe_T_t, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f'path point {name!r}: pose must be a finite 4 x 4 matrix')
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError(f'path point {name!r}: rotation is not a proper rotation matrix')
        if not math.isfinite(float(angle)):
            raise ValueError(f'path point {name!r}: angle must be finite (rad), got {angle!r}')
        self.name = str(name)
        self.angle = float(angle)
        self.pipe_T_t = T

    def __repr__(self):
        return (f'PathPoint({self.name!r}, angle={math.degrees(self.angle):.1f} deg, '
                f't={np.round(self.pipe_T_t[:3, 3], 4).tolist()})')


class TorchPath:
    """An ordered list of `PathPoint` and the nominal pipe pose in the world (or None)."""

    def __init__(self, points, world_T_pipe=None):
        self.points = list(points)
        if not self.points:
            raise ValueError('a torch path needs at least one point')
        names = [p.name for p in self.points]
        if len(set(names)) != len(names):
            raise ValueError('path point names must be unique')
        self.world_T_pipe = None if world_T_pipe is None else np.asarray(world_T_pipe, float)

    def __len__(self):
        return len(self.points)

    def __iter__(self):
        return iter(self.points)

    def __getitem__(self, k):
        return self.points[k]

    def fingerprint(self):
        """A short text that changes when any pose changes (for resume safety).

        Values are rounded to 1e-9 and -0.0 counted as 0.0, so that a path read back from
        its file (quaternions, rounding ~1e-16) has the fingerprint of the path written.
        """
        h = hashlib.sha256()
        for p in self.points:
            h.update(p.name.encode())
            h.update((np.round(np.append(p.pipe_T_t.ravel(), p.angle), 9) + 0.0).tobytes())
        return f'{len(self.points)}:{h.hexdigest()[:16]}'


def circumferential_path(n_points, step=math.radians(5.0), start=0.0, tcp_axis_distance=0.0):
    """`n_points` ideal points every `step` rad from `start` rad about the pipe axis."""
    if not (isinstance(n_points, (int, np.integer)) and n_points >= 1):
        raise ValueError(f'n_points must be a positive integer, got {n_points!r}')
    pts = []
    for k in range(n_points):
        a = start + k * step
        pts.append(PathPoint(f'p{k:03d}', a, torch_pose_on_pipe(a, tcp_axis_distance)))
    return TorchPath(pts)


def _point_from_row(row, k, what):
    try:
        t = [float(row[c]) for c in ('x', 'y', 'z')]
        q = [float(row[c]) for c in ('qx', 'qy', 'qz', 'qw')]
        angle = float(row.get('angle') or 0.0)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f'{what} row {k + 1}: needs numbers in columns '
                         f'{", ".join(CSV_FIELDS[1:])}: {exc}') from exc
    T = pose_from_dict({'translation': t, 'rotation': q}, f'{what} row {k + 1}')
    return PathPoint(row.get('name') or f'p{k:03d}', angle, T)


def path_from_dict(d, what='path'):
    """Parse the YAML layout of the module docstring."""
    if not isinstance(d, dict) or not isinstance(d.get('points'), list):
        raise ValueError(f'{what}: expected a mapping with a list `points`')
    frame = d.get('frame', 'pipe')
    if frame != 'pipe':
        raise ValueError(f'{what}: preplanned paths are given in the pipe frame, got '
                         f'frame {frame!r}')
    pts = []
    for k, p in enumerate(d['points']):
        if not isinstance(p, dict):
            raise ValueError(f'{what}: point {k} is not a mapping')
        T = pose_from_dict(p, f'{what} point {k}')
        pts.append(PathPoint(p.get('name', f'p{k:03d}'), p.get('angle', 0.0), T))
    wTp = d.get('world_T_pipe')
    return TorchPath(pts, None if wTp is None else pose_from_dict(wTp, f'{what} world_T_pipe'))


def path_to_dict(path):
    d = {'frame': 'pipe'}
    if path.world_T_pipe is not None:
        d['world_T_pipe'] = pose_to_dict(path.world_T_pipe)
    d['points'] = [dict(name=p.name, angle=p.angle, **pose_to_dict(p.pipe_T_t))
                   for p in path.points]
    return d


def load_path(filename):
    """Load a preplanned path from .yaml / .yml or .csv; ValueError names what is wrong."""
    filename = os.fspath(filename)
    ext = os.path.splitext(filename)[1].lower()
    if ext not in ('.yaml', '.yml', '.csv'):
        raise ValueError(f'path file {filename}: unknown extension {ext!r}; use .yaml or .csv')
    try:
        with open(filename, newline='') as f:
            text = f.read()
    except OSError as exc:
        raise ValueError(f'cannot read path file {filename}: {exc}') from exc
    if ext in ('.yaml', '.yml'):
        try:
            d = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ValueError(f'path file {filename} is not valid YAML: {exc}') from exc
        return path_from_dict(d, filename)
    rows = list(csv.DictReader(io.StringIO(text)))
    missing = set(CSV_FIELDS[2:]) - set(rows[0] if rows else ())
    if not rows or missing:
        raise ValueError(f'path file {filename}: expected a CSV header '
                         f'{",".join(CSV_FIELDS)} and at least one row')
    return TorchPath([_point_from_row(r, k, filename) for k, r in enumerate(rows)])


def poses_to_csv_text(names, angles, poses, extra=None):
    """CSV text of poses (4 x 4, m) with the columns of `CSV_FIELDS` (+ `extra` columns)."""
    extra = extra or {}
    out = io.StringIO()
    w = csv.writer(out, lineterminator='\n')
    w.writerow(CSV_FIELDS + tuple(extra))
    for k, (n, a, T) in enumerate(zip(names, angles, poses)):
        q = matrix_to_quaternion(np.asarray(T)[:3, :3])
        w.writerow([n, repr(float(a))] + [repr(float(v)) for v in np.asarray(T)[:3, 3]]
                   + [repr(float(v)) for v in q] + [extra[c][k] for c in extra])
    return out.getvalue()


def save_path(filename, path):
    """Write a preplanned path (.yaml or .csv) atomically."""
    filename = os.fspath(filename)
    if filename.lower().endswith('.csv'):
        text = poses_to_csv_text([p.name for p in path], [p.angle for p in path],
                                 [p.pipe_T_t for p in path])
    else:
        text = yaml.safe_dump(path_to_dict(path), sort_keys=False)
    write_text(filename, text)
