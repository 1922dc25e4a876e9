<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS transports for an SLVS graph that other machines see too (e.g. RViz on a
  workstation; ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET). scripts/env.sh uses it when the range
  is not LOCALHOST and FASTRTPS_DEFAULT_PROFILES_FILE is unset.
  - Shared memory with a 32 MiB segment and 4 MiB messages between the nodes on the cell
    PC (see fastdds_localhost.xml);
  - UDPv4 on every interface for discovery and for subscribers on other machines.
  Large images to another machine still go over UDP: subscribe there only to what you need.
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
      <transport_id>slvs_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="slvs_network" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>slvs_shm</transport_id>
        <transport_id>slvs_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
