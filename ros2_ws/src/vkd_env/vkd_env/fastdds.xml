<?xml version="1.0" encoding="UTF-8" ?>
<!--
  vkd's Fast DDS participant profile (vkd_env.dds): Fast DDS's own transports, shared memory and
  UDPv4, with 4 MB shared-memory segments instead of the default 512 KB. A full-size frame (600x400
  or 500x500 rgb8, 720-750 KB) does not fit a 512 KB segment, so by default it travels over UDP in
  64 KB fragments; with this profile it goes through shared memory (measured on 2 cores: a 600x400
  rgb8 round trip 251-258/s with p99 4.9-5.1 ms, against 163-188/s with p99 15.7-15.9 ms).
  vkd's nodes use it unless FASTRTPS_DEFAULT_PROFILES_FILE or FASTDDS_DEFAULT_PROFILES_FILE names
  another file (or VKD_FASTDDS_PROFILE=off); export FASTRTPS_DEFAULT_PROFILES_FILE=<this file> to
  give a camera driver the same.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>vkd_shm</transport_id>
      <type>SHM</type>
      <segment_size>4194304</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>vkd_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="vkd_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>vkd_shm</transport_id>
        <transport_id>vkd_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
