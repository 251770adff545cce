<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for large camera images between processes on ONE machine:
  shared-memory transport first, UDP restricted to the loopback interface.
  Use it when images are larger than the default 192x320 (e.g. 720p ZED-size views):
    export FASTRTPS_DEFAULT_PROFILES_FILE=$(pwd)/config/fastdds_shm.xml
  for every process of the graph (node, policy client, recorder). See README.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>ctrl_world_shm</transport_id>
      <type>SHM</type>
      <!-- 64 MiB: room for a 15-frame burst of three 720p bgra8 images. -->
      <segment_size>67108864</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>ctrl_world_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="ctrl_world_shared_memory" is_default_profile="true">
    <rtps>
      <useBuiltinTransports>false</useBuiltinTransports>
      <userTransports>
        <transport_id>ctrl_world_shm</transport_id>
        <transport_id>ctrl_world_udp_loopback</transport_id>
      </userTransports>
    </rtps>
  </participant>
</profiles>
