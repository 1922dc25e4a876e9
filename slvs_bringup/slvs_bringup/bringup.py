"""Start scripts: the whole SLVS graph from the parameter files in slvs_bringup/config.

Variants:

- ``sim_twist`` (a): simulation, Twist straight to sim_camera;
- ``sim_egm`` (b): simulation through egm_bridge and the EGM controller emulator;
- ``real`` (c): the real cell (camera, projector, ABB robot over EGM).

Usage (entry point `bringup`, i.e. ``ros2 run slvs_bringup bringup``)::

    bringup sim_egm [--composed] [--params-file F ...] [--record BAG [TOPIC ...]]

Each node runs in its own process as `ros2 run` would start it, or (``--composed``) all in
this process. Parameters: config/common.yaml, then config/<variant>.yaml, then each
--params-file (later wins), then run-time overrides of the caller. Ctrl-C stops the graph
cleanly; a node that dies is reported and the robot is stopped (slvs_bringup.supervisor).
"""

import argparse
import os
import random
import socket
import sys

from slvs_bringup.supervisor import load_params_files, NodeSpec, params_for_node, Supervisor

#: name -> (package, executable, 'module:Class')
NODES = {
    'trigger_driver': ('slvs_phase', 'trigger_driver',
                       'slvs_phase.nodes.trigger_driver:TriggerDriver'),
    'phase_decoder': ('slvs_phase', 'phase_decoder',
                      'slvs_phase.nodes.phase_decoder:PhaseDecoder'),
    'feature_extractor': ('slvs_phase', 'feature_extractor',
                          'slvs_phase.nodes.feature_extractor:FeatureExtractor'),
    'servo_controller': ('slvs_servo', 'servo_controller',
                         'slvs_servo.nodes.servo_controller:ServoController'),
    'egm_bridge': ('slvs_servo', 'egm_bridge', 'slvs_servo.nodes.egm_bridge:EgmBridge'),
    'sim_camera': ('slvs_sim', 'sim_camera', 'slvs_sim.nodes.sim_camera:SimCamera'),
    'sim_egm_robot': ('slvs_sim', 'sim_egm_robot', 'slvs_sim.nodes.sim_egm_robot:SimEgmRobot'),
}

_PIPELINE = ['trigger_driver', 'phase_decoder', 'feature_extractor', 'servo_controller']
VARIANTS = {
    'sim_twist': _PIPELINE + ['sim_camera'],
    'sim_egm': _PIPELINE + ['egm_bridge', 'sim_egm_robot', 'sim_camera'],
    'real': _PIPELINE + ['egm_bridge'],
}


def config_dir():
    """slvs_bringup/config: the installed share folder, else the source tree."""
    try:
        from ament_index_python.packages import get_package_share_directory
        d = os.path.join(get_package_share_directory('slvs_bringup'), 'config')
        if os.path.isdir(d):
            return d
    except (ImportError, LookupError):
        pass
    return os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'config')


def _ephemeral_range():
    try:
        with open('/proc/sys/net/ipv4/ip_local_port_range') as f:
            low, high = (int(v) for v in f.read().split())
        return low, high
    except (OSError, ValueError):
        return 32768, 60999


def free_udp_port(address='127.0.0.1', rng=None):
    """A UDP port on `address` that is free now (for the simulated EGM link).

    Taken below the kernel's ephemeral range: a port the kernel handed out for port 0 and
    that was released again is the first it hands out next, so the EGM emulator's own
    socket (bound to port 0) would take the bridge's port.
    """
    rng = rng or random.Random()
    low, _ = _ephemeral_range()
    top = max(low, 20001)
    for _ in range(200):
        port = rng.randrange(20000, top)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind((address, port))
            except OSError:
                continue
            return port
    raise RuntimeError(f'no free UDP port on {address} in 20000..{top - 1}')


def node_specs(variant, params_files=(), overrides=None, nodes=None):
    """The NodeSpecs of a variant with their merged parameters.

    Parameters
    ----------
    variant : str
        A key of VARIANTS.
    params_files : sequence of str
        Extra ROS params files applied after config/common.yaml and config/<variant>.yaml.
    overrides : dict, optional
        {node name: {param: value}} applied last.
    nodes : sequence of str, optional
        Start only these (default: the variant's list).
    """
    if variant not in VARIANTS:
        raise ValueError(f'unknown variant {variant!r}; choose one of {", ".join(VARIANTS)}')
    files = [os.path.join(config_dir(), 'common.yaml'),
             os.path.join(config_dir(), f'{variant}.yaml'), *params_files]
    docs = load_params_files(files)
    overrides = overrides or {}
    unknown = set(overrides) - set(NODES)
    if unknown:
        raise ValueError(f'overrides for unknown nodes: {sorted(unknown)}')
    specs = []
    for name in nodes or VARIANTS[variant]:
        pkg, exe, cls = NODES[name]
        params = params_for_node(docs, name)
        params.update(overrides.get(name, {}))
        specs.append(NodeSpec(pkg, exe, cls, name, params))
    if variant == 'sim_egm':
        by = {s.name: s for s in specs}
        if 'egm_bridge' in by and 'sim_egm_robot' in by:
            port = by['egm_bridge'].params.get('port') or free_udp_port()
            by['egm_bridge'].params['port'] = port
            by['sim_egm_robot'].params['bridge_port'] = port
    return specs


def main(argv=None):
    p = argparse.ArgumentParser(prog='bringup', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('variant', choices=sorted(VARIANTS))
    p.add_argument('--composed', action='store_true',
                   help='all nodes in this process (each with its own executor and thread)')
    p.add_argument('--params-file', action='append', default=[],
                   help='extra ROS params file (repeatable; later wins)')
    p.add_argument('--run-dir', default=None, help='logs and generated params (default: a '
                   'new folder under /tmp)')
    p.add_argument('--keep-on-death', action='store_true',
                   help='keep the other nodes running after one died (robot still stopped)')
    p.add_argument('--record', metavar='BAG', help='also record to this MCAP bag')
    p.add_argument('--topics', nargs='*', default=None,
                   help='topics to record (default: all)')
    p.add_argument('--nodes', nargs='+', default=None, metavar='NODE',
                   help="start only these of the variant's nodes (one PC of a cell split "
                   'over several: README "Running on two PCs")')
    ns = p.parse_args(sys.argv[1:] if argv is None else argv)
    run_dir = ns.run_dir or os.path.join('/tmp', f'slvs-bringup-{os.getpid()}')
    try:
        if ns.nodes:
            unknown = set(ns.nodes) - set(VARIANTS[ns.variant])
            if unknown:
                raise ValueError(f'--nodes: {sorted(unknown)} not in {ns.variant} '
                                 f'({", ".join(VARIANTS[ns.variant])})')
        specs = node_specs(ns.variant, ns.params_file, nodes=ns.nodes)
    except ValueError as exc:
        print(f'bringup: {exc}', file=sys.stderr)
        return 2
    _warn_socket_buffers()
    sup = Supervisor(specs, run_dir, composed=ns.composed, echo=True,
                     on_death='keep' if ns.keep_on_death else 'shutdown')
    print(f'[bringup] {ns.variant}: {", ".join(s.name for s in specs)} '
          f'({"composed" if ns.composed else "one process each"}); logs in {run_dir}',
          flush=True)
    recorder = None
    code = 0
    try:
        sup.start()
        sup.wait_for_nodes(60.0)
        print('[bringup] all nodes up; Ctrl-C to stop', flush=True)
        if ns.record:
            recorder = _RecorderThread(ns.record, ns.topics)
        code = sup.run()
    except KeyboardInterrupt:
        pass
    except (RuntimeError, TimeoutError, FileNotFoundError) as exc:
        print(f'[bringup] {exc}', file=sys.stderr)
        sup.stop_robot()
        code = 1
    finally:
        if recorder is not None:
            recorder.close()
        codes = sup.shutdown()
        for name, c in codes.items():
            print(f'[bringup] {name} exited with code {c}', flush=True)
    return code


def _warn_socket_buffers():
    """Say so when the DDS profile asks for socket buffers the kernel caps (network use)."""
    from slvs_bringup import netsetup
    profile = os.environ.get('FASTRTPS_DEFAULT_PROFILES_FILE')
    if not profile or os.path.basename(profile) == 'fastdds_localhost.xml':
        return
    try:
        warnings = netsetup.check_socket_buffers(profile)
    except (OSError, ValueError) as exc:
        warnings = [f'cannot read the DDS profile {profile}: {exc}']
    for w in warnings:
        print(f'[bringup] warning: {w}', file=sys.stderr, flush=True)


class _RecorderThread:
    """A BagRecorder on its own context and thread (for --record)."""

    def __init__(self, bag, topics):
        from slvs_bringup.recorder import BagRecorder
        from slvs_bringup.rosutil import GraphPeer
        self.peer = GraphPeer('slvs_bringup_recorder', threads=1)
        self.rec = BagRecorder(self.peer.node, bag, dict.fromkeys(topics or ()))

    def close(self):
        self.rec.close()
        self.peer.close()


if __name__ == '__main__':
    sys.exit(main())
