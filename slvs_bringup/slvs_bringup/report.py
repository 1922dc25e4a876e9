"""Report folder of a path run: table, plots, JSON and a short Markdown summary.

The per-point table, a bar plot like the paper's Fig. 15, convergence plots of one point
like its Fig. 13.

Inputs are the rows and summary of `slvs_bringup.evaluation` (m, rad); the report shows
millimetres and degrees. Plots use matplotlib's Agg backend (no display needed).
"""

import json
import math
import os

import numpy as np
from slvs_bringup.evaluation import PAPER_IMPROVEMENT
from slvs_phase import atomic


def _mm(v):
    return v * 1000.0


def _deg(v):
    return math.degrees(v)


def format_table(names, rows, summary, markdown=False):
    """The per-point table (mm, deg) with mean, RMSE and max lines, as text or Markdown.

    The stat lines of the seam column are those of the absolute corrected seam offsets.
    """
    head = ['point', 'OLP dist mm', 'OLP angle deg', 'corr dist mm', 'corr angle deg',
            'corr seam mm']
    body = []
    for n, r in zip(names, rows):
        body.append([n, f'{_mm(r["olp_distance"]):.3f}', f'{_deg(r["olp_angle"]):.3f}',
                     f'{_mm(r["corrected_distance"]):.3f}', f'{_deg(r["corrected_angle"]):.3f}',
                     f'{_mm(r["corrected_seam"]):+.3f}'])
    for stat in ('mean', 'rmse', 'max'):
        o, c = summary['olp'], summary['corrected']
        seam = f'{_mm(c["seam"][stat]):.3f}' if 'seam' in c else ''
        body.append([stat, f'{_mm(o["distance"][stat]):.3f}', f'{_deg(o["angle"][stat]):.3f}',
                     f'{_mm(c["distance"][stat]):.3f}', f'{_deg(c["angle"][stat]):.3f}', seam])
    imp = summary['improvement']
    foot = (f'improvement of the mean: distance {100 * imp["distance"]:.1f} % '
            f'(paper {100 * PAPER_IMPROVEMENT["distance"]:.1f} %), angle '
            f'{100 * imp["angle"]:.1f} % (paper {100 * PAPER_IMPROVEMENT["angle"]:.1f} %)')
    if markdown:
        lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
        lines += ['| ' + ' | '.join(r) + ' |' for r in body]
        return '\n'.join(lines) + '\n\n' + foot + '\n'
    widths = [max(len(head[i]), *(len(r[i]) for r in body)) for i in range(len(head))]
    fmt = '  '.join('{:>%d}' % w for w in widths)
    lines = [fmt.format(*head), '  '.join('-' * w for w in widths)]
    lines += [fmt.format(*r) for r in body]
    return '\n'.join(lines) + '\n' + foot + '\n'


def _pyplot():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def plot_bars(filename, names, rows):
    """Paper Fig. 15: distance and angle error per point, offline programming vs corrected."""
    plt = _pyplot()
    x = np.arange(len(names))
    fig, axes = plt.subplots(2, 1, figsize=(max(6.0, 0.5 * len(names) + 3), 6.0), sharex=True)
    for ax, key, conv, unit in ((axes[0], 'distance', _mm, 'mm'),
                                (axes[1], 'angle', _deg, 'deg')):
        olp = [conv(r[f'olp_{key}']) for r in rows]
        cor = [conv(r[f'corrected_{key}']) for r in rows]
        ax.bar(x - 0.2, olp, 0.4, label='offline programming')
        ax.bar(x + 0.2, cor, 0.4, label='this method (corrected)')
        ax.set_ylabel(f'{key} error ({unit})')
        ax.grid(axis='y', alpha=0.3)
    axes[0].legend()
    axes[1].set_xticks(x)
    axes[1].set_xticklabels(names, rotation=45 if len(names) > 12 else 0)
    axes[1].set_xlabel('path point')
    fig.suptitle('Torch axis vs pipe axis: offline programming and corrected path')
    fig.tight_layout()
    _save(fig, filename)
    plt.close(fig)


def plot_convergence(filename, trace, title='one path point'):
    """Paper Fig. 13: feature errors, commanded velocity and camera trajectory of one point.

    `trace` holds lists: 't' (s), 'error' (n x 5: m, m, m, 1, 1), 'twist' (n x 6: m/s,
    rad/s) and optionally 'position' (m x 3 camera positions, m) with 'position_t'.
    """
    plt = _pyplot()
    t = np.asarray(trace.get('t', []), float)
    err = np.asarray(trace.get('error', []), float).reshape(-1, 5)
    tw = np.asarray(trace.get('twist', []), float).reshape(-1, 6)
    pos = np.asarray(trace.get('position', []), float).reshape(-1, 3)
    fig = plt.figure(figsize=(12.0, 4.0))
    ax = fig.add_subplot(1, 3, 1)
    for i, lab in enumerate(('e x_o (mm)', 'e y_s (mm)', 'e z_o (mm)')):
        ax.plot(t[:len(err)], err[:, i] * 1000.0, label=lab)
    ax2 = ax.twinx()
    for i, lab in ((3, 'e u (x100)'), (4, 'e w (x100)')):
        ax2.plot(t[:len(err)], err[:, i] * 100.0, '--', label=lab)
    ax.set_xlabel('time (s)')
    ax.set_title('feature error')
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7)
    ax = fig.add_subplot(1, 3, 2)
    for i, lab in enumerate(('vx', 'vy', 'vz')):
        ax.plot(t[:len(tw)], tw[:, i] * 1000.0, label=f'{lab} (mm/s)')
    for i, lab in enumerate(('wx', 'wy', 'wz')):
        ax.plot(t[:len(tw)], np.degrees(tw[:, 3 + i]), '--', label=f'{lab} (deg/s)')
    ax.set_xlabel('time (s)')
    ax.set_title('commanded camera velocity')
    ax.legend(fontsize=7)
    ax = fig.add_subplot(1, 3, 3, projection='3d')
    if len(pos):
        p = (pos - pos[0]) * 1000.0
        ax.plot(p[:, 0], p[:, 1], p[:, 2])
        ax.scatter(*p[0], marker='o', label='start')
        ax.scatter(*p[-1], marker='x', label='end')
        ax.legend(fontsize=7)
    ax.set_xlabel('x (mm)')
    ax.set_ylabel('y (mm)')
    ax.set_zlabel('z (mm)')
    ax.set_title('camera trajectory (world, from start)')
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, filename)
    plt.close(fig)


def _save(fig, filename):
    """Save a figure atomically (slvs_phase.atomic), as PNG."""
    atomic.write(filename, lambda f: fig.savefig(f, format='png', dpi=110))


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def write_report(folder, names, rows, summary, trace=None, trace_name='', meta=None):
    """Write report.json, summary.md, fig15_errors.png and (with a trace) fig13_point.png.

    Returns the paths written, by kind.
    """
    os.makedirs(folder, exist_ok=True)
    out = {'json': os.path.join(folder, 'report.json'),
           'markdown': os.path.join(folder, 'summary.md'),
           'bars': os.path.join(folder, 'fig15_errors.png')}
    plot_bars(out['bars'], names, rows)
    if trace:
        out['convergence'] = os.path.join(folder, 'fig13_point.png')
        plot_convergence(out['convergence'], trace, f'servo at path point {trace_name}')
    data = {'meta': meta or {}, 'summary': summary,
            'points': [dict(name=n, **r) for n, r in zip(names, rows)],
            'paper_improvement': PAPER_IMPROVEMENT}
    atomic.write_text(out['json'], json.dumps(_jsonable(data), indent=1) + '\n')
    imp = summary['improvement']
    beats = (imp['distance'] > PAPER_IMPROVEMENT['distance']
             and imp['angle'] > PAPER_IMPROVEMENT['angle'])
    md = ['# SLVS path run: offline programming vs corrected path', '']
    for k, v in (meta or {}).items():
        if isinstance(v, (str, int, float)):
            md.append(f'- {k}: {v}')
    md += ['', format_table(names, rows, summary, markdown=True),
           f"Beats the paper's mean improvements (73.5 % distance, 82.5 % angle): "
           f'{"yes" if beats else "no"}.', '', '![errors per point](fig15_errors.png)', '']
    if trace:
        md += [f'![convergence at {trace_name}](fig13_point.png)', '']
    atomic.write_text(out['markdown'], '\n'.join(md))
    return out
