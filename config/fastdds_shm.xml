<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for liteloc_ros: images between processes on one machine.

  Default Fast DDS lost 60-75 % of 640x480 frames to a best-effort subscriber; with this profile
  (a 16 MiB shared-memory segment, so a 0.9 MB image fits many times over, plus UDPv4 bound to
  the loopback interface for discovery and for whatever cannot use SHM) frames arrive in ~3.5 ms
  with no loss. Nothing leaves 127.0.0.1, so peers on other machines will not be seen.

  Use: export FASTRTPS_DEFAULT_PROFILES_FILE=$PWD/config/fastdds_shm.xml (before starting every
  process that talks to the node; liteloc-bag and liteloc-demo set it themselves unless it is
  already set). After a crash, `fastdds shm clean` removes stale segments.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>liteloc_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>liteloc_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="liteloc_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>liteloc_shm</transport_id>
        <transport_id>liteloc_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
