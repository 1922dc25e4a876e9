"""render_preview: a PNG of one rendered fringe frame beside the true U_p map.

    render_preview out.png [--pose desired|initial] [--features x_o y_s z_o u w]
                           [--roll RAD] [--frame INDEX] [--rig RIG.yaml] [--seed N]

Left: the camera image of pattern INDEX (default 15, a high-frequency frame) of the
default pattern set; right: the true projector column U_p (colour map 0 .. projector
width, black where no lit pipe), with the groove in white. The PNG is written atomically.
"""

import argparse
import os
import sys

import cv2
import numpy as np
from slvs_phase.atomic import write_bytes
from slvs_phase.calibration import default_rig, load_rig
from slvs_phase.features import pose_from_features
from slvs_phase.patterns import default_pattern_set

from slvs_sim.render import Renderer
from slvs_sim.scene import PipeScene

POSES = {'desired': [0.05, 0.0, 0.45, 0.8, 1.0], 'initial': [0.03, 0.0, 0.5, 0.5, -0.2]}


def preview_image(rig, features, roll=0.0, frame=15, seed=0):
    """The side-by-side preview, BGR uint8 (H, 2 W, 3)."""
    ps = default_pattern_set()
    if not 0 <= frame < ps.count:
        raise ValueError(f'frame must be 0 .. {ps.count - 1}, got {frame}')
    r = Renderer(rig, PipeScene(), ps)
    g = r.geometry(pose_from_features(features, roll))
    img = r.frame(g, ps.patterns()[frame], np.random.default_rng(seed))
    if img.dtype != np.uint8:
        img = (img >> 4).astype(np.uint8)
    left = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    up = np.nan_to_num(g.U_p / rig.projector.width * 255.0, nan=0.0)
    right = cv2.applyColorMap(np.clip(up, 0, 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    right[~g.lit_mask] = 0
    right[g.groove_mask] = 255
    out = np.hstack([left, right])
    h = out.shape[0]
    scale = max(0.5, h / 1024)
    s = ' '.join(f'{v:g}' for v in features)
    labels = ((f'frame {frame}, s = [{s}]', 10),
              (f'true U_p (0 .. {rig.projector.width} px)', img.shape[1] + 10))
    for text, x in labels:
        cv2.putText(out, text, (x, int(30 * scale)), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    (255, 255, 255), max(1, int(2 * scale)), cv2.LINE_AA)
    return out


def write_png(path, image):
    """Write a PNG atomically (slvs_phase.atomic)."""
    ok, buf = cv2.imencode('.png', image)
    if not ok:
        raise ValueError(f'cannot encode a PNG for {os.fspath(path)}')
    write_bytes(path, buf.tobytes())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('output', help='PNG file to write')
    ap.add_argument('--pose', choices=sorted(POSES), default='desired',
                    help="the paper's desired or initial features (default desired)")
    ap.add_argument('--features', type=float, nargs=5, metavar=('X_O', 'Y_S', 'Z_O', 'U', 'W'),
                    help='features instead of --pose (m, m, m, -, -)')
    ap.add_argument('--roll', type=float, default=0.0, help='roll about the pipe axis, rad')
    ap.add_argument('--frame', type=int, default=15, help='frame index of the pattern set')
    ap.add_argument('--rig', default='', help='rig YAML (default: the 1280 x 1024 sim rig)')
    ap.add_argument('--seed', type=int, default=0, help='noise seed')
    a = ap.parse_args(argv)
    try:
        rig = load_rig(a.rig) if a.rig else default_rig(2)
        features = a.features if a.features else POSES[a.pose]
        write_png(a.output, preview_image(rig, features, a.roll, a.frame, a.seed))
    except ValueError as exc:
        print(f'render_preview: {exc}', file=sys.stderr)
        return 2
    print(f'wrote {a.output}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
