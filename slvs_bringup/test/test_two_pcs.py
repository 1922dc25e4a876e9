"""The cell PC and the compute PC apart: two network namespaces over one veth link (issue 18).

The cell PC runs trigger_driver and sim_camera (the camera, the projector and the robot
side), the compute PC phase_decoder, feature_extractor and servo_controller. Each PC has
the profile `slvs_bringup.netsetup` makes for it (UDP on its cell address and loopback,
shared memory inside the PC, unicast discovery to loopback and the other PC) and its
environment (`netsetup.node_env`), exactly as the README's "Running on two PCs" tells a
user. Needs root; skips with the reason elsewhere.
"""

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from slvs_bringup import netns, netsetup
from slvs_bringup.bringup import node_specs
from slvs_bringup.supervisor import executable_path, flatten_params
import yaml

pytestmark = pytest.mark.process

REASON = netns.unavailable()
DESIRED = (0.05, 0.0, 0.45, 0.8, 1.0)          # the paper's s*
INITIAL = (0.0506, 0.0004, 0.4506, 0.8, 1.0)   # ~0.8 mm from it
GRAPH = ('trigger_driver', 'sim_camera', 'phase_decoder', 'feature_extractor',
         'servo_controller')
# frames cross the link: only the camera side on the cell PC
CELL_NODES = ('trigger_driver', 'sim_camera')
# the recommended split: frames stay on the PC with the camera; features and cmd_vel cross
FRAMES_LOCAL = ('trigger_driver', 'sim_camera', 'phase_decoder', 'feature_extractor')
CLIENT = os.path.join(os.path.dirname(__file__), 'two_pcs_client.py')


@pytest.fixture(scope='module')
def net(tmp_path_factory):
    if REASON:
        pytest.skip(REASON)
    d = tmp_path_factory.mktemp('two_pcs')
    with netns.TwoHosts() as hosts:
        env = {}
        for h, other in ((hosts.cell, hosts.compute), (hosts.compute, hosts.cell)):
            profile = str(d / f'{h.hostname}.xml')
            with open(profile, 'w') as f:
                f.write(netsetup.profile_xml(h.address, [other.address]))
            env[h.ns] = dict(os.environ, PYTHONUNBUFFERED='1', **netsetup.node_env(profile))
            env[h.ns].pop('ROS_STATIC_PEERS', None)
        hosts.env = env
        hosts.dir = d
        yield hosts


def test_hosts_are_handed_out_with_both_link_ends_running():
    """A participant started right away finds its cell address (IFF_UP and IFF_RUNNING)."""
    if REASON:
        pytest.skip(REASON)
    with netns.TwoHosts(subnet='10.231.18') as hosts:
        for h in (hosts.cell, hosts.compute):
            r = subprocess.run(['ip', 'netns', 'exec', h.ns, sys.executable, '-c',
                                'from slvs_bringup.netns import interface_flags; '
                                f'print(interface_flags("{h.interface}"))'],
                               capture_output=True, text=True, check=True)
            flags = int(r.stdout)
            assert flags & 0x41 == 0x41, f'{h.interface}: flags {flags:#x}'   # UP, RUNNING


def _probe(net, src, dst, size, count=20, period=0.05):
    """(received, median ms, p90 ms, bytes on dst's link) for `count` frames src -> dst."""
    c0 = dst.counters()
    cmd = [sys.executable, '-m', 'slvs_bringup.linkprobe']
    sub = dst.popen(cmd + ['sub', '--count', str(count), '--timeout', '60'],
                    env=net.env[dst.ns], stdout=subprocess.PIPE, text=True)
    try:
        assert json.loads(sub.stdout.readline()) == {'ready': True}
        pub = src.popen(cmd + ['pub', '--size', size, '--count', str(count), '--period',
                               str(period)], env=net.env[src.ns], stdout=subprocess.PIPE,
                        text=True)
        pub_out = pub.communicate(timeout=120)[0]
        out = sub.communicate(timeout=120)[0]
    finally:
        for p in (sub,):
            if p.poll() is None:
                p.kill()
    assert pub.returncode == 0, pub_out
    r = json.loads(out.strip().splitlines()[-1])
    c1 = dst.counters()
    lat = np.asarray(r['latency_ms'])
    return (r['received'], float(np.median(lat)) if lat.size else float('nan'),
            float(np.percentile(lat, 90)) if lat.size else float('nan'), c1[0] - c0[0])


def test_frames_cross_the_link_without_loss_beside_loopback(net):
    """1280 x 1024 and 2560 x 2048 mono8 at 20 Hz over the veth link and inside one PC."""
    rows = []
    for size in ('1280x1024', '2560x2048'):
        w, h = (int(v) for v in size.split('x'))
        for where, src, dst in (('veth (cell -> compute)', net.cell, net.compute),
                                ('same PC (compute)', net.compute, net.compute)):
            got, med, p90, link_bytes = _probe(net, src, dst, size)
            rows.append((size, where, got, med, p90, link_bytes / 1e6))
            assert got == 20, f'{size} {where}: {got} of 20 frames'
            if src is not dst:
                # every byte crossed the link (no shared memory between the two PCs)
                assert link_bytes >= 20 * w * h
    print('\n| frames | path | received | median ms | p90 ms | link MB |')
    print('|---|---|---|---|---|---|')
    for size, where, got, med, p90, mb in rows:
        print(f'| {size} mono8 x 20 @ 20 Hz | {where} | {got}/20 | {med:.1f} | {p90:.1f} | '
              f'{mb:.1f} |')


def _start_graph(net, run_dir, overrides, cell_nodes):
    specs = {s.name: s for s in node_specs('sim_twist', overrides=overrides)}
    procs = {}
    compute_nodes = [n for n in GRAPH if n not in cell_nodes]
    for host, names in ((net.cell, cell_nodes), (net.compute, compute_nodes)):
        for name in names:
            spec = specs[name]
            params = run_dir / f'{name}.yaml'
            with open(params, 'w') as f:
                yaml.safe_dump({f'/slvs/{name}': {'ros__parameters':
                                                  flatten_params(spec.params)}}, f)
            log = open(run_dir / f'{name}.log', 'wb')
            procs[name] = (host.popen([executable_path(spec.package, spec.executable),
                                       '--ros-args', '--params-file', str(params)],
                                      env=net.env[host.ns], stdout=log,
                                      stderr=subprocess.STDOUT, start_new_session=True), log)
    return procs


def _stop_graph(procs):
    import signal
    codes = {}
    for name, (p, log) in procs.items():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for name, (p, log) in procs.items():
        try:
            codes[name] = p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            codes[name] = p.wait(10)
        log.close()
    return codes


def _run_goal(net, run_dir, drop=None, timeout=240.0, cell_nodes=CELL_NODES):
    """One goal with the graph split over the PCs; drop=(after_s, for_s) cuts the link."""
    from slvs_phase.calibration import default_rig, save_rig
    rig = default_rig(1)
    rig.camera = rig.camera.scaled(4)               # 640 x 512: quick captures
    rig_file = str(run_dir / 'rig.yaml')
    save_rig(rig, rig_file)
    overrides = {'sim_camera': {'rig_file': rig_file, 'initial_features': list(INITIAL)},
                 'servo_controller': {'capture_timeout': 8.0, 'max_lost_features': 3}}
    procs = _start_graph(net, run_dir, overrides, cell_nodes)
    cut = {}
    c0 = net.compute.counters()
    try:
        client = net.compute.popen([sys.executable, CLIENT, ','.join(map(str, DESIRED)),
                                    str(timeout)], env=net.env[net.compute.ns],
                                   stdout=subprocess.PIPE, text=True)
        line = client.stdout.readline()
        assert line.startswith('accepted'), line + client.communicate(timeout=30)[0]
        t_accept = float(line.split()[1])
        lines = []
        if drop is not None:
            line = client.stdout.readline()          # the servo's first move
            assert line.startswith('moving'), line + client.communicate(timeout=30)[0]

            def cutter():
                time.sleep(drop[0])   # into the goal, then the outage of drop[1] s
                cut['down'] = time.time()
                net.compute.link(False)
                time.sleep(drop[1])
                net.compute.link(True)
                cut['up'] = time.time()
            t = threading.Thread(target=cutter, daemon=True)
            t.start()
        out = client.communicate(timeout=timeout + 30)[0]
        lines.append(out)
        if drop is not None:
            t.join(drop[0] + drop[1] + 5)
    finally:
        net.compute.link(True)
        codes = _stop_graph(procs)
    c1 = net.compute.counters()
    result = json.loads(out.strip().splitlines()[-1])
    result['link_mb'] = (c1[0] - c0[0] + c1[1] - c0[1]) / 1e6
    result['t_accept'] = t_accept
    result.update(cut)
    result['codes'] = codes
    return result


@pytest.mark.parametrize('cell_nodes', [CELL_NODES, FRAMES_LOCAL],
                         ids=['frames_cross', 'frames_local'])
def test_one_servo_goal_converges_across_the_link(net, tmp_path, cell_nodes):
    r = _run_goal(net, tmp_path, cell_nodes=cell_nodes)
    assert r['error'] is None, r['error']
    assert r['converged'], r['message']
    if cell_nodes is CELL_NODES:
        assert r['maps'], 'no phase map on the compute PC'
    assert all(c == 0 for c in r['codes'].values()), r['codes']
    print(f"\n{'+'.join(cell_nodes)} on the cell PC: converged in {r['iterations']} "
          f"iterations, {r['link_mb']:.1f} MB over the link (640 x 512 camera)")


def test_link_down_for_two_seconds_holds_zero_velocity(net, tmp_path):
    """The link drops mid-goal: no motion while features are stale, outcome reported."""
    r = _run_goal(net, tmp_path, drop=(0.1, 2.0))
    assert r['error'] is None, r['error']
    assert 'down' in r and 'up' in r
    step_time, republish_rate = 0.2, 50.0
    # runs of non-zero twists, each ended by a zero one: [first arrival, count]. The
    # client's arrival times lag the servo under load, so no window on them: no step may
    # start while the link is down, and the one in flight at the cut ends by itself
    # (a step's republished twists, + 3)
    bursts, moving = [], False
    for t, v, w in r['twists']:
        if v > 0 or w > 0:
            if not moving:
                bursts.append([t, 0])
            bursts[-1][1] += 1
        moving = v > 0 or w > 0
    started = [b for b in bursts if r['down'] < b[0] < r['up']]
    assert not started, f'{len(started)} steps started while the link was down: {started}'
    in_flight = [b for b in bursts if b[0] <= r['down']]
    assert in_flight and in_flight[-1][1] <= step_time * republish_rate + 3, in_flight
    during = [tw for tw in r['twists'] if r['down'] + step_time + 0.1 < tw[0] < r['up']]
    # the goal was alive when the link went down, and its outcome is reported either way:
    # converged after the link came back, or aborted with a reason the client reads
    assert any(tw[1] > 0 for tw in r['twists'] if tw[0] < r['down'])
    assert r['converged'] or r['message'], r
    assert all(c == 0 for c in r['codes'].values()), r['codes']
    # maps only from complete sequences: none is stamped inside the outage window
    inside = [m for m in r['maps'] if r['down'] + 0.05 < m[1] < r['up'] - 0.05]
    assert not inside, f'maps from sequences broken by the outage: {inside}'
    print(f"\nlink down {r['up'] - r['down']:.1f} s: converged={r['converged']} "
          f"iterations={r.get('iterations')} message={r.get('message')!r}; "
          f'{len(during)} twists while down, no step started')
