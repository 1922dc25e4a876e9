"""ABB RAPID module text for a (corrected) torch path: robtargets and a tooldata.

RAPID conventions: positions in millimetres, orientations as quaternions [q1, q2, q3, q4]
= [w, x, y, z] (q1 >= 0 here), robtargets [trans, rot, robconf, extax] with 9E+09 for
unused external axes. Poses come in as 4 x 4 matrices in metres (SI inside SLVS).
"""

import datetime
import math
import re

import numpy as np
from slvs_phase.geometry import matrix_to_quaternion_wxyz

_IDENT = re.compile(r'^[A-Za-z][A-Za-z0-9_]{0,31}$')
_EXTAX = '[9E+09,9E+09,9E+09,9E+09,9E+09,9E+09]'


def _check_ident(name, what):
    if not _IDENT.match(name):
        raise ValueError(f'{what} {name!r} is not a RAPID identifier (a letter, then up to '
                         f'31 letters, digits or underscores)')
    return name


def _num(v):
    """A RAPID num literal: plain decimals, no exponent for ordinary values."""
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f'RAPID values must be finite, got {v}')
    text = f'{v:.6f}'.rstrip('0').rstrip('.')
    return '0' if text in ('-0', '') else text


def pose_to_rapid(T):
    """(trans, rot) RAPID literals of a 4 x 4 pose in metres: '[x,y,z]' mm, '[q1,q2,q3,q4]'."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f'expected a 4 x 4 pose, got shape {T.shape}')
    q = matrix_to_quaternion_wxyz(T[:3, :3])  # RAPID order [w, x, y, z], q1 >= 0
    trans = '[' + ','.join(_num(v * 1000.0) for v in T[:3, 3]) + ']'
    rot = '[' + ','.join(_num(round(v, 9)) for v in q) + ']'
    return trans, rot


def robtarget_literal(T, robconf=(0, 0, 0, 0)):
    """A robtarget literal for pose T (m); robconf [cf1, cf4, cf6, cfx]."""
    trans, rot = pose_to_rapid(T)
    conf = '[' + ','.join(str(int(c)) for c in robconf) + ']'
    return f'[{trans},{rot},{conf},{_EXTAX}]'


def tooldata_literal(e_T_t, mass=1.0, cog=(0.0, 0.0, 0.1)):
    """A tooldata literal [robhold, tframe, loaddata] for the TCP pose in the flange (m)."""
    trans, rot = pose_to_rapid(e_T_t)
    cog_mm = '[' + ','.join(_num(c * 1000.0) for c in cog) + ']'
    return f'[TRUE,[{trans},{rot}],[{_num(mass)},{cog_mm},[1,0,0,0],0,0,0]]'


def rapid_module(module_name, names, poses, e_T_t=None, tool_name='tSlvsTorch',
                 array_name='pSlvsPath', comment='', robconf=(0, 0, 0, 0)):
    """The text of a RAPID module holding the path as named robtargets and an array.

    Parameters
    ----------
    module_name : str
        RAPID module name.
    names : sequence of str
        Point names; each becomes the robtarget `p_<name>` (must form RAPID identifiers).
    poses : sequence of (4, 4) arrays
        TCP poses in the work object (here wobj0, the robot base), metres.
    e_T_t : (4, 4) array, optional
        The torch TCP in the flange; written as a PERS tooldata `tool_name` when given.
    comment : str
        Lines written as RAPID comments at the top.

    Raises
    ------
    ValueError
        An identifier is not valid RAPID or the lengths differ.
    """
    _check_ident(module_name, 'module name')
    _check_ident(array_name, 'array name')
    names, poses = list(names), list(poses)
    if len(names) != len(poses) or not names:
        raise ValueError(f'need one pose per name and at least one point; got {len(names)} '
                         f'names and {len(poses)} poses')
    idents = [_check_ident('p_' + n, 'robtarget name') for n in names]
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M:%S UTC')
    lines = [f'MODULE {module_name}']
    lines.append(f'    ! Written by slvs_bringup on {stamp}.')
    for c in comment.splitlines():
        lines.append(f'    ! {c}'.rstrip())
    lines.append('    ! Positions in mm in wobj0 (robot base); orientations [q1,q2,q3,q4] = '
                 '[w,x,y,z].')
    if e_T_t is not None:
        _check_ident(tool_name, 'tool name')
        lines.append(f'    PERS tooldata {tool_name} := {tooldata_literal(e_T_t)};')
    for ident, T in zip(idents, poses):
        lines.append(f'    CONST robtarget {ident} := {robtarget_literal(T, robconf)};')
    lines.append(f'    CONST num nSlvsPoints := {len(idents)};')
    body = ',\n        '.join(idents)
    lines.append(f'    CONST robtarget {array_name}{{{len(idents)}}} := [\n        {body}];')
    lines.append('ENDMODULE')
    return '\n'.join(lines) + '\n'
