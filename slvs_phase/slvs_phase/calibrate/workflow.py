"""The calibration workflow from a saved capture: analyse, calibrate, write rig and report.

Outputs (all written atomically):
- the rig YAML (slvs_phase.calibration format: CameraInfo-style camera and projector
  blocks, p_T_c, e_T_c, e_T_t);
- <report>/rig_report.yaml, hand_eye_report.yaml or tcp_report.yaml: the figures
  (reprojection RMS of camera and projector, per-view residuals, skipped views with
  reasons, coverage; the touches' residuals);
- <report>/rig_residuals.png or hand_eye_residuals.png: per-view residual bars (needs
  matplotlib; skipped with a note in the report when it is missing).
"""

import io
import os

import numpy as np
from slvs_phase.atomic import write_bytes, write_text as atomic_write_text
from slvs_phase.calibrate import hand_eye as he
from slvs_phase.calibrate.capture import Capture
from slvs_phase.calibrate.rig import analyse_view, calibrate_rig, RigOptions
from slvs_phase.calibrate.tcp import calibrate_tcp, touches_from_dict, touches_to_dict
from slvs_phase.calibration import pose_to_dict, read_yaml, Rig, save_rig
import yaml


def _plot(path, title, names, series):
    """Per-view residual bars; returns a note ('' when written)."""
    try:
        import matplotlib
        matplotlib.use('Agg')
        import matplotlib.pyplot as plt
    except ImportError:
        return 'matplotlib is not installed: no residual plot'
    fig, ax = plt.subplots(figsize=(max(6.0, 0.35 * len(names)), 3.5))
    x = np.arange(len(names))
    w = 0.8 / max(len(series), 1)
    for k, (label, vals) in enumerate(series.items()):
        ax.bar(x + (k - (len(series) - 1) / 2) * w,
               [np.nan if v is None else v for v in vals], w, label=label)
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=90, fontsize=7)
    ax.set_ylabel('reprojection RMS, px')
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format='png', dpi=100, metadata={'Software': None})
    plt.close(fig)
    write_bytes(path, buf.getvalue())
    return ''


def run_rig(capture, nominal, out_yaml, report_dir=None, options=RigOptions(), progress=None):
    """Calibrate camera + projector from a rig capture; write the rig YAML and report.

    Parameters
    ----------
    capture : Capture or path
    nominal : Rig
        Start values and the e_T_c / e_T_t carried over.
    out_yaml : path
    report_dir : path, optional
    progress : callable(str), optional
        Gets a line per view and per step.

    Returns
    -------
    RigCalibration
    """
    say = progress or (lambda s: None)
    cap = capture if isinstance(capture, Capture) else Capture(capture)
    if cap.kind != 'rig':
        raise ValueError(f'{cap.folder} is a {cap.kind} capture, not a rig capture')
    if not isinstance(nominal, Rig):
        raise TypeError('nominal must be a slvs_phase.calibration.Rig')
    views = []
    for k, name in enumerate(cap.views):
        v = analyse_view(name, cap.frames(name), cap.board, cap.sequence, options)
        views.append(v)
        if v.used:
            lit = int(np.isfinite(v.projector_px[:, 0]).sum())
            extra = f'; projector: {v.projector_reason}' if v.projector_reason else ''
            say(f'[{k + 1}/{len(cap.views)}] {name}: {len(v.ids)} corners, {lit} lit, '
                f'blur {v.blur_px:.2f} px{extra}')
        else:
            say(f'[{k + 1}/{len(cap.views)}] {name}: skipped, {v.reason}')
    res = calibrate_rig(views, cap.board, nominal, options, progress=say)
    for m in res.messages:
        say(m)
    if not res.messages:
        say('coverage: corners in every region of the camera and the projector image')
    save_rig(res.rig, out_yaml)
    say(f'rig written to {out_yaml}: camera RMS {res.camera_rms:.3f} px, projector RMS '
        f'{res.projector_rms:.3f} px')
    if report_dir:
        os.makedirs(report_dir, exist_ok=True)
        summ = res.summary()
        names = list(res.per_view)
        note = _plot(os.path.join(report_dir, 'rig_residuals.png'),
                     'rig calibration: per-view reprojection RMS', names,
                     {'camera': [res.per_view[n]['camera_rms_px'] for n in names],
                      'projector': [res.per_view[n]['projector_rms_px'] for n in names]})
        if note:
            summ['messages'].append(note)
        summ['c_T_target'] = {n: pose_to_dict(T) for n, T in res.c_T_target.items()}
        atomic_write_text(os.path.join(report_dir, 'rig_report.yaml'),
                          yaml.safe_dump(summ, sort_keys=False))
        say(f'report: {os.path.join(report_dir, "rig_report.yaml")}'
            + ('' if note else f', {os.path.join(report_dir, "rig_residuals.png")}'))
    return res


def run_hand_eye(capture, rig, out_yaml, report_dir=None, method='tsai', w_T_target=None,
                 progress=None):
    """e_T_c from a hand-eye capture with a calibrated rig; writes the rig with it.

    Returns
    -------
    HandEyeResult
    """
    say = progress or (lambda s: None)
    cap = capture if isinstance(capture, Capture) else Capture(capture)
    if cap.kind != 'hand_eye':
        raise ValueError(f'{cap.folder} is a {cap.kind} capture, not a hand_eye capture')
    views = []
    for k, name in enumerate(cap.views):
        v = he.analyse_view(name, cap.frames(name)[0], cap.poses[name], cap.board,
                            rig.camera)
        views.append(v)
        say(f'[{k + 1}/{len(cap.views)}] {name}: '
            + (f'{len(v.ids)} corners' if v.used else f'skipped, {v.reason}'))
    res = he.calibrate_hand_eye(views, cap.board, rig.camera, method, w_T_target,
                                progress=say)
    out = Rig(rig.camera, rig.projector, rig.p_T_c, res.e_T_c, rig.e_T_t, rig.camera_frame,
              rig.projector_frame)
    save_rig(out, out_yaml)
    say(f'rig with e_T_c written to {out_yaml}: reprojection RMS {res.rms_px:.3f} px')
    if report_dir:
        os.makedirs(report_dir, exist_ok=True)
        summ = res.summary()
        summ.update(e_T_c=pose_to_dict(res.e_T_c), e_T_c_initial=pose_to_dict(res.e_T_c_initial),
                    b_T_target=pose_to_dict(res.b_T_target), w_T_b=pose_to_dict(res.w_T_b),
                    w_T_b_robot_world=pose_to_dict(res.w_T_b_shah))
        names = list(res.per_view)
        note = _plot(os.path.join(report_dir, 'hand_eye_residuals.png'),
                     f'hand-eye ({method}): per-view reprojection RMS', names,
                     {'camera': [res.per_view[n]['rms_px'] for n in names]})
        if note:
            summ['messages'].append(note)
        atomic_write_text(os.path.join(report_dir, 'hand_eye_report.yaml'),
                          yaml.safe_dump(summ, sort_keys=False))
        say(f'report: {os.path.join(report_dir, "hand_eye_report.yaml")}')
    return res


def save_touches(path, touches):
    """Write touch-up poses (slvs_phase.calibrate.tcp.Touch) as YAML, atomically."""
    atomic_write_text(path, yaml.safe_dump(touches_to_dict(touches), sort_keys=False))


def load_touches(path):
    """Touch-up poses from a YAML file written by `save_touches` (or by hand)."""
    d = read_yaml(path, 'touch file')
    try:
        return touches_from_dict(d)
    except ValueError as exc:
        raise ValueError(f'{path}: {exc}') from exc


def run_tcp(touches, rig, out_yaml, report_dir=None, orientation=True, progress=None):
    """e_T_t from touch-up poses; writes the rig with it (and the report).

    Parameters
    ----------
    touches : path or sequence of Touch
    rig : Rig
        Everything but e_T_t is carried over; its e_T_t is the nominal tool.
    orientation : bool
        Take the tool axes from the 'z' / 'x' touches (False: keep the nominal rotation,
        only the TCP position is calibrated).

    Returns
    -------
    slvs_phase.calibrate.tcp.TcpResult
    """
    say = progress or (lambda s: None)
    if isinstance(touches, (str, os.PathLike)):
        touches = load_touches(touches)
    if not orientation:
        touches = [t for t in touches if t.kind == 'point']
    res = calibrate_tcp(touches, rig.e_T_t)
    for name, r in res.residuals.items():
        say(f'{name}: {1e3 * r:.3f} mm from the reference tip')
    for m in res.messages:
        say(m)
    out = Rig(rig.camera, rig.projector, rig.p_T_c, rig.e_T_c, res.e_T_t, rig.camera_frame,
              rig.projector_frame)
    save_rig(out, out_yaml)
    say(f'rig with e_T_t written to {out_yaml}: touches RMS {1e3 * res.rms:.3f} mm, '
        f'orientation from {res.orientation}')
    if report_dir:
        os.makedirs(report_dir, exist_ok=True)
        summ = res.summary()
        summ.update(e_T_t=pose_to_dict(res.e_T_t), e_T_t_nominal=pose_to_dict(rig.e_T_t))
        atomic_write_text(os.path.join(report_dir, 'tcp_report.yaml'),
                          yaml.safe_dump(summ, sort_keys=False))
        say(f'report: {os.path.join(report_dir, "tcp_report.yaml")}')
    return res
