"""RAPID I/O of the path optimiser: robtarget text in, PERS variables over RWS.

The RapidLink interface the cells use (slvs_bringup.cells.RapidCell): `get(var)` and
`set(var, value)` on the PERS variables of module SLVS_PathOpt (values as RAPID text),
and `wait_for(var, value, timeout)` -> bool. `RwsRapidLink` implements it on a real
controller through RWS (abb-robot-client); slvs_sim.rapid_emulator.SimRapidController in
simulation. The module text the optimiser writes is slvs_bringup.rapid.
"""

import re
import time

import numpy as np
from slvs_phase.geometry import quaternion_wxyz_to_matrix

#: The RAPID module whose PERS variables the path optimiser uses (docs/rapid/SLVS_PathOpt.mod;
#: slvs_sim.rapid_emulator names the module it emulates the same way).
RAPID_MODULE = 'SLVS_PathOpt'
_ROBTARGET = re.compile(r'\[\[([^\]]*)\],\[([^\]]*)\]')

__all__ = ['RAPID_MODULE', 'parse_robtarget', 'RwsRapidLink']


def parse_robtarget(text):
    """A 4 x 4 pose (m) from a RAPID robtarget value '[[x,y,z],[q1,q2,q3,q4],...]' (mm).

    Raises
    ------
    ValueError
        If `text` is not a robtarget with 3 positions and 4 quaternion values.
    """
    m = _ROBTARGET.search(text.replace(' ', ''))
    if not m:
        raise ValueError(f'not a RAPID robtarget: {text!r}')
    try:
        t = np.array([float(v) for v in m.group(1).split(',')]) / 1000.0
        q = np.array([float(v) for v in m.group(2).split(',')])
    except ValueError as exc:
        raise ValueError(f'robtarget with a value that is not a number: {text!r}') from exc
    if t.shape != (3,) or q.shape != (4,):
        raise ValueError(f'robtarget needs 3 positions and 4 quaternion values: {text!r}')
    T = np.eye(4)
    T[:3, :3] = quaternion_wxyz_to_matrix(q)      # RAPID [q1, q2, q3, q4] = [w, x, y, z]
    T[:3, 3] = t
    return T


class RwsRapidLink:
    """RAPID PERS variables of the SLVS_PathOpt module on a real controller, over RWS.

    RWS answers requests and pushes nothing here, so `wait_for` polls the variable every
    `poll` s (the only polling of the optimiser; the controller is remote).
    """

    def __init__(self, url, username=None, password=None, task='T_ROB1', module=RAPID_MODULE,
                 poll=0.02):
        from abb_robot_client.rws import RWS
        self._rws = RWS(url, username, password)
        self.task, self.module = task, module
        self.poll = float(poll)
        self.error = None

    def get(self, var):
        """The value text of PERS variable `var`."""
        return self._rws.get_rapid_variable(f'{self.module}/{var}', self.task)

    def set(self, var, value):  # noqa: A003 (the RapidLink interface)
        """Set PERS variable `var` to the text `value`."""
        self._rws.set_rapid_variable(f'{self.module}/{var}', value, self.task)

    def wait_for(self, var, value, timeout):
        """Poll until `var` == `value` (True) or `timeout` s pass (False)."""
        deadline = time.monotonic() + timeout
        while self.get(var) != value:
            if time.monotonic() > deadline:
                return False
            time.sleep(self.poll)
        return True
