"""DDS across PCs: the Fast DDS profile of one cell network and the kernel buffers it needs.

A cell with the camera PC and the compute PC apart (README "Running on two PCs") gives each
PC a profile made by `profile_xml` (or `python -m slvs_bringup.netsetup profile ...`):

- UDPv4 bound to the cell network's address of this PC (and 127.0.0.1 for its own nodes),
  nothing on other interfaces;
- shared memory between the nodes of the same PC (32 MiB segments, as on one machine);
- socket buffers large enough for a burst of image fragments (default 4 MiB; the kernel
  caps them at net.core.rmem_max / wmem_max, which `check_socket_buffers` compares);
- discovery by unicast only: the participant listens for discovery on its cell address
  and 127.0.0.1 (no multicast locator) and announces itself to 127.0.0.1 (its own PC) and
  to the other PCs (the profile's initial peers). The nodes run with
  ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT (`NODE_ENV`), which leaves discovery to
  the profile.

Why not ROS_STATIC_PEERS with the LOCALHOST range (Jazzy's own way to name peers): with
that range rmw_fastrtps adds an any-address discovery locator, and with a whitelisted UDP
transport the participant then sends every datagram twice, from an output socket bound to
its address and from one bound to 0.0.0.0: twice the bytes on the link (measured in
network namespaces: 54 MB on the veth for 26 MB of frames; 27 MB with this profile).

`check_socket_buffers(profile)` returns a warning for each buffer the kernel would cap;
`python -m slvs_bringup.netsetup check [PROFILE]` prints them and the sysctl lines to fix
it, and bringup prints them at start when the profile is not the localhost one.
"""

import argparse
import ipaddress
import os
import sys
import xml.etree.ElementTree as ET

DEFAULT_BUFFER = 4 * 1024 * 1024
SHM_SEGMENT = 32 * 1024 * 1024
SHM_MESSAGE = 4 * 1024 * 1024
_NS = 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'


def _address(a, what):
    try:
        return str(ipaddress.IPv4Address(a))
    except ValueError as exc:
        raise ValueError(f'{what} must be an IPv4 address, got {a!r}') from exc


# The environment of every node that uses a profile of `profile_xml`, beside
# FASTRTPS_DEFAULT_PROFILES_FILE: discovery as the profile says (no ROS_STATIC_PEERS).
NODE_ENV = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SYSTEM_DEFAULT'}


def node_env(profile):
    """The environment variables (dict) of a node on a PC with the profile file `profile`."""
    return dict(NODE_ENV, FASTRTPS_DEFAULT_PROFILES_FILE=os.path.abspath(profile))


def _locators(addresses, indent):
    return ''.join(f'\n{indent}<locator><udpv4><address>{a}</address></udpv4></locator>'
                   for a in addresses)


def profile_xml(address, peers=(), buffer_bytes=DEFAULT_BUFFER, shm=True,
                name='slvs_cell_network'):
    """Fast DDS profile text for a PC at `address` on the cell network.

    Parameters
    ----------
    address : str
        This PC's IPv4 address on the cell network (UDP binds it and 127.0.0.1 only).
    peers : sequence of str
        The IPv4 addresses of the other PCs on the cell network (discovery is unicast to
        them and to 127.0.0.1).
    buffer_bytes : int
        UDP send and receive socket buffer, bytes (>= 65536).
    shm : bool
        Shared memory between the nodes of this PC.
    """
    address = _address(address, 'address')
    if isinstance(peers, str):
        raise TypeError(f'peers must be a list of IPv4 addresses, got the string {peers!r}')
    peers = [_address(p, 'peer') for p in peers]
    buffer_bytes = int(buffer_bytes)
    if buffer_bytes < 65536:
        raise ValueError(f'buffer_bytes must be >= 65536, got {buffer_bytes}')
    shm_desc = f"""
    <transport_descriptor>
      <transport_id>slvs_shm</transport_id>
      <type>SHM</type>
      <segment_size>{SHM_SEGMENT}</segment_size>
      <maxMessageSize>{SHM_MESSAGE}</maxMessageSize>
    </transport_descriptor>""" if shm else ''
    shm_use = '\n        <transport_id>slvs_shm</transport_id>' if shm else ''
    shm_note = 'shared memory between the nodes of this PC;' if shm else 'no shared memory;'
    return f"""<?xml version="1.0" encoding="UTF-8" ?>
<!--
  SLVS cell network profile for the PC at {address} (made by slvs_bringup.netsetup).
  UDP on {address} and 127.0.0.1 only; {shm_note}
  socket buffers {buffer_bytes} bytes (need net.core.rmem_max and wmem_max >= that).
  Discovery: unicast only, to 127.0.0.1 and the peers {', '.join(peers) or '(none)'};
  start the nodes with ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT (leaves it to this file).
-->
<profiles xmlns="{_NS}">
  <transport_descriptors>{shm_desc}
    <transport_descriptor>
      <transport_id>slvs_udp_cell</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>{buffer_bytes}</sendBufferSize>
      <receiveBufferSize>{buffer_bytes}</receiveBufferSize>
      <interfaceWhiteList>
        <address>{address}</address>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="{name}" is_default_profile="true">
    <rtps>
      <builtin>
        <metatrafficUnicastLocatorList>{_locators((address, '127.0.0.1'), ' ' * 10)}
        </metatrafficUnicastLocatorList>
        <initialPeersList>{_locators(('127.0.0.1', *peers), ' ' * 10)}
        </initialPeersList>
      </builtin>
      <sendSocketBufferSize>{buffer_bytes}</sendSocketBufferSize>
      <listenSocketBufferSize>{buffer_bytes}</listenSocketBufferSize>
      <userTransports>{shm_use}
        <transport_id>slvs_udp_cell</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
"""


def profile_buffers(path):
    """The largest socket buffer sizes (send, receive) a profile file asks for, bytes."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ValueError(f'{path} is not a valid XML profile: {exc}') from exc
    send = recv = 0
    for el in root.iter():
        tag = el.tag.split('}')[-1]
        if el.text is None or not el.text.strip().isdigit():
            continue
        if tag in ('sendBufferSize', 'sendSocketBufferSize'):
            send = max(send, int(el.text))
        elif tag in ('receiveBufferSize', 'listenSocketBufferSize'):
            recv = max(recv, int(el.text))
    return send, recv


def kernel_limits(proc='/proc/sys/net/core'):
    """(wmem_max, rmem_max) of this kernel, bytes (None where unreadable)."""
    out = []
    for f in ('wmem_max', 'rmem_max'):
        try:
            with open(os.path.join(proc, f)) as fh:
                out.append(int(fh.read().strip()))
        except (OSError, ValueError):
            out.append(None)
    return tuple(out)


def check_socket_buffers(path, proc='/proc/sys/net/core'):
    """Warnings (list of str) for each buffer of the profile the kernel would cap."""
    send, recv = profile_buffers(path)
    wmax, rmax = kernel_limits(proc)
    warnings = []
    for what, want, have, key in (('send', send, wmax, 'wmem_max'),
                                  ('receive', recv, rmax, 'rmem_max')):
        if want and have is not None and have < want:
            warnings.append(
                f'{os.path.basename(path)} asks for {want} byte UDP {what} buffers but '
                f'net.core.{key} is {have}: the kernel caps them and large images lose '
                f'fragments. Fix: sudo sysctl -w net.core.{key}={want} (and in '
                f'/etc/sysctl.d/60-slvs.conf to keep it)')
    return warnings


def _main(argv=None):
    ap = argparse.ArgumentParser(prog='python -m slvs_bringup.netsetup',
                                 description=__doc__.split('\n\n')[0])
    sub = ap.add_subparsers(dest='cmd', required=True)
    p = sub.add_parser('profile', help='write the Fast DDS profile of one PC')
    p.add_argument('--address', required=True, help="this PC's address on the cell network")
    p.add_argument('--peer', action='append', default=[], help='another PC (repeat)')
    p.add_argument('--buffer', type=int, default=DEFAULT_BUFFER, help='socket buffer, bytes')
    p.add_argument('--no-shm', action='store_true', help='no shared memory on this PC')
    p.add_argument('-o', '--output', required=True)
    c = sub.add_parser('check', help='compare a profile with the kernel socket limits')
    c.add_argument('profile', nargs='?', default=os.environ.get('FASTRTPS_DEFAULT_PROFILES_FILE'))
    a = ap.parse_args(argv)
    try:
        if a.cmd == 'profile':
            text = profile_xml(a.address, a.peer, a.buffer, shm=not a.no_shm)
            from slvs_phase.atomic import write_text
            write_text(a.output, text)
            print(f'wrote {a.output}; start every node of this PC with:')
            for k, v in node_env(a.output).items():
                print(f'  export {k}={v}')
            for w in check_socket_buffers(a.output):
                print(f'warning: {w}', file=sys.stderr)
            return 0
        if not a.profile:
            print('netsetup check: no profile given and FASTRTPS_DEFAULT_PROFILES_FILE unset',
                  file=sys.stderr)
            return 2
        warnings = check_socket_buffers(a.profile)
        for w in warnings:
            print(f'warning: {w}')
        if not warnings:
            print(f'{a.profile}: the kernel allows its socket buffers')
        return 1 if warnings else 0
    except (ValueError, OSError) as exc:
        print(f'netsetup {a.cmd}: {exc}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(_main())
