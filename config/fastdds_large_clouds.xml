<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS transports for LiDAR-sized messages (a 120k-point PointCloud2 is ~2 MB): shared memory with a 16 MB
     segment (the default 0.5 MB one sends such a message over UDP instead) and UDP socket buffers of 4 MB (the
     kernel's default 208 KB overflows on one message's fragments, and best effort never resends them).
     Measured with the demo bag at 10 Hz into an idle best-effort subscriber on this machine: 57-59 of 100 clouds
     arrive with the defaults (FASTDDS_BUILTIN_TRANSPORTS=LARGE_DATA: 59), 100 of 100 with this profile.
     Use: export FASTRTPS_DEFAULT_PROFILES_FILE=<this file>, in the shell of the publisher and of the node. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_large</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp_large</transport_id>
      <type>UDPv4</type>
      <receiveBufferSize>4194304</receiveBufferSize>
      <sendBufferSize>4194304</sendBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="hd2reg_large_clouds" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_large</transport_id>
        <transport_id>udp_large</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
