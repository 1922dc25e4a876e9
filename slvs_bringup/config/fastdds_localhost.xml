<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS transports for an SLVS graph on one machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST).

  scripts/env.sh points FASTRTPS_DEFAULT_PROFILES_FILE here unless it is already set.
  - Shared memory with a 32 MiB segment per participant and 4 MiB messages (larger ones
    go as 4 MiB fragments through shared memory): a 1280 x 1024 32FC1 phase map crosses
    processes in ~15 ms, a 2560 x 2048 one in ~55 ms; without this profile (rmw's localhost
    set-up) large images went over UDP loopback: ~75 ms and ~205 ms. Measured with
    bench/bench_latency.py, which prints it. Fast DDS touches the whole segment when a
    participant starts (RAM per process), and a killed process leaves its segment in
    /dev/shm: the test session and `./slvs demo` remove segments no process maps
    (slvs_bringup.shm_clean). 256 MiB segments were no faster.
  - UDPv4 bound to 127.0.0.1 only (discovery and fallback): nothing leaves the machine.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>slvs_shm</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
      <maxMessageSize>4194304</maxMessageSize>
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
