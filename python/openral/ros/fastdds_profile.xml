<?xml version="1.0" encoding="UTF-8" ?>
<!--
  openral's Fast DDS profile: lets large messages (camera images) travel through shared memory.

  Fast DDS's implicit shared-memory segment is 512 KiB, so a 1280x720 rgb8 image (2.7 MB) falls
  back to fragmented UDP, where best-effort delivery loses almost every frame. This profile gives
  each participant a 16 MiB segment (room for about four 720p or two 1080p rgb8 frames in flight)
  and keeps UDPv4 for discovery and for peers on other hosts.

  openral.ros applies it (FASTDDS_DEFAULT_PROFILES_FILE) before ROS 2 starts, unless that variable
  is already set; it generates a larger one when frames need more. ROS nodes of your own may use
  it too: export FASTDDS_DEFAULT_PROFILES_FILE=<this file>.
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>openral_shm</transport_id>
        <type>SHM</type>
        <segment_size>16777216</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>openral_udp</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="openral_large_data" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>openral_shm</transport_id>
          <transport_id>openral_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
