<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile for processes we do not start that publish camera frames to the recorder
     (README "Recording an ALOHA"): in the driver's launch, set
       FASTRTPS_DEFAULT_PROFILES_FILE=<athena_ros share>/config/fastdds_drivers.xml
     Shared memory with a 256 MiB segment for peers on this machine (the stock 512 KiB segment
     cannot hold one 480x640 rgb8 frame: frames are fragmented through it, it fills, and every
     topic of the process, joint states and /action included, waits for retransmissions),
     and UDPv4 as stock for peers on other machines.
     The segment holds what a stalled subscriber has not read yet: 256 MiB is 2.4 s of an
     ALOHA's four cameras from one process (64 MiB lost frames in a 1.5 s stall of the
     recorder); pages are used, in RAM, as the segment fills. A 100 ms heartbeat period (stock:
     3 s) repairs what a subscriber missed within 0.1 s instead of up to 3 s (RESULTS.md
     "Recorder with stock publishers: the stalls"). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>athena_drivers_shm</transport_id>
      <type>SHM</type>
      <segment_size>268435456</segment_size>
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
  <data_writer profile_name="athena_drivers_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>100000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
