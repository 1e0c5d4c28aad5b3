<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile for processes we do not start that publish camera frames to the recorder
     (README "Recording an ALOHA"): in the driver's launch, set
       FASTRTPS_DEFAULT_PROFILES_FILE=<athena_ros share>/config/fastdds_drivers.xml
     Shared memory with a 64 MiB segment for peers on this machine (the stock 512 KiB segment
     cannot hold one 480x640 rgb8 frame: frames are fragmented through it, it fills, and every
     topic of the process, joint states and /action included, waits for retransmissions),
     and UDPv4 as stock for peers on other machines. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>athena_drivers_shm</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>athena_drivers_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="athena_drivers" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>athena_drivers_shm</transport_id>
        <transport_id>athena_drivers_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
