<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS transports for an SLVS graph on one machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST).

  scripts/env.sh points FASTRTPS_DEFAULT_PROFILES_FILE here unless it is already set.
  - Shared memory with a 256 MiB segment and 64 MiB messages: a 2560 x 2048 32FC1 phase map
    (21 MB) or a burst of 20 full-resolution fringe frames (105 MB) crosses processes in
    one piece. Fast DDS's default segment is 0.5 MiB, so large images went over UDP
    loopback in 64 KB fragments: 1280 x 1024 32FC1 ~75 ms, 2560 x 2048 ~205 ms between
    processes; with this profile ~11 ms and ~45 ms (bench/bench_latency.py prints it).
    tmpfs pages are only used as far as messages need them.
  - UDPv4 bound to 127.0.0.1 only (discovery and fallback): nothing leaves the machine.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>slvs_shm</transport_id>
      <type>SHM</type>
      <segment_size>268435456</segment_size>
      <maxMessageSize>67108864</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>slvs_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="slvs_localhost" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>slvs_shm</transport_id>
        <transport_id>slvs_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
