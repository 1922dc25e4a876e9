"""The per-PC Fast DDS profile and the kernel socket-buffer check (issue 18)."""

import xml.etree.ElementTree as ET

import pytest
from slvs_bringup import netsetup


def _proc(tmp_path, wmem, rmem):
    d = tmp_path / 'core'
    d.mkdir()
    (d / 'wmem_max').write_text(f'{wmem}\n')
    (d / 'rmem_max').write_text(f'{rmem}\n')
    return str(d)


def test_profile_binds_the_cell_address_and_loopback_only(tmp_path):
    text = netsetup.profile_xml('10.1.2.3', buffer_bytes=1 << 22)
    root = ET.fromstring(text)
    ns = {'f': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    udp = [t for t in root.iterfind('.//f:transport_descriptor', ns)
           if t.find('f:type', ns).text == 'UDPv4']
    assert len(udp) == 1
    assert [a.text for a in udp[0].iterfind('f:interfaceWhiteList/f:address', ns)] == \
        ['10.1.2.3', '127.0.0.1']
    assert root.find('.//f:useBuiltinTransports', ns).text == 'false'
    f = tmp_path / 'p.xml'
    f.write_text(text)
    assert netsetup.profile_buffers(str(f)) == (1 << 22, 1 << 22)
    no_shm = ET.fromstring(netsetup.profile_xml('10.1.2.3', shm=False))
    kinds = [t.find('f:type', ns).text for t in no_shm.iterfind('.//f:transport_descriptor', ns)]
    assert kinds == ['UDPv4']


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match='address must be an IPv4 address'):
        netsetup.profile_xml('cell-pc')
    with pytest.raises(ValueError, match='buffer_bytes must be >= 65536'):
        netsetup.profile_xml('10.0.0.1', buffer_bytes=1000)
    with pytest.raises(ValueError, match='peer must be an IPv4 address'):
        netsetup.profile_xml('10.0.0.1', ['10.0.0.2', 'x'])
    with pytest.raises(TypeError, match='peers must be a list'):
        netsetup.profile_xml('10.0.0.1', '10.0.0.2')
    assert netsetup.node_env('/p/cell.xml') == {
        'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SYSTEM_DEFAULT',
        'FASTRTPS_DEFAULT_PROFILES_FILE': '/p/cell.xml'}


def test_discovery_is_unicast_to_loopback_and_the_peers():
    root = ET.fromstring(netsetup.profile_xml('10.1.2.3', ['10.1.2.4', '10.1.2.5']))
    ns = {'f': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    builtin = root.find('.//f:participant/f:rtps/f:builtin', ns)

    def addresses(tag):
        return [a.text for a in builtin.iterfind(f'f:{tag}/f:locator/f:udpv4/f:address', ns)]
    assert addresses('metatrafficUnicastLocatorList') == ['10.1.2.3', '127.0.0.1']
    assert addresses('initialPeersList') == ['127.0.0.1', '10.1.2.4', '10.1.2.5']
    assert builtin.find('f:metatrafficMulticastLocatorList', ns) is None


def test_socket_buffer_check_warns_with_the_fix(tmp_path):
    f = tmp_path / 'p.xml'
    f.write_text(netsetup.profile_xml('10.1.2.3', buffer_bytes=8 << 20))
    ok = netsetup.check_socket_buffers(str(f), _proc(tmp_path, 16 << 20, 16 << 20))
    assert ok == []
    (tmp_path / 'core' / 'rmem_max').write_text('212992\n')
    warns = netsetup.check_socket_buffers(str(f), str(tmp_path / 'core'))
    assert len(warns) == 1
    assert 'net.core.rmem_max is 212992' in warns[0]
    assert 'sysctl -w net.core.rmem_max=8388608' in warns[0]
    bad = tmp_path / 'bad.xml'
    bad.write_text('<profiles')
    with pytest.raises(ValueError, match='not a valid XML profile'):
        netsetup.check_socket_buffers(str(bad))


def test_command_line_writes_the_profile_and_the_environment(tmp_path, capsys):
    out = tmp_path / 'cell.xml'
    assert netsetup._main(['profile', '--address', '10.9.0.1', '--peer', '10.9.0.2',
                           '-o', str(out)]) == 0
    text = capsys.readouterr().out
    assert f'FASTRTPS_DEFAULT_PROFILES_FILE={out}' in text
    assert 'ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT' in text
    assert '<address>10.9.0.2</address>' in out.read_text()   # the peer: an initial peer
    assert '10.9.0.1' in out.read_text()
    assert netsetup._main(['profile', '--address', 'nope', '-o', str(out)]) == 2
