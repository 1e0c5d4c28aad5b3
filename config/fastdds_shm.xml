<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile the athena_ros nodes use by default on one machine (README "Stack notes"):
     shared-memory transport only, with a 64 MiB segment so that 4 cameras of 480x640 rgb8
     frames fit (the stock 512 KiB segment drops most of them under best-effort QoS).
     The nodes set FASTRTPS_DEFAULT_PROFILES_FILE to this file unless it is already set or
     ATHENA_DDS_PROFILE=off; other processes on the graph may use it the same way.
     A node killed with SIGKILL leaves its segment in /dev/shm (fastrtps_*); Fast DDS reclaims
     segments of dead processes at the next start. Graphs spanning machines need UDP: set
     ATHENA_DDS_PROFILE=off (or your own profile file).
     port_queue_capacity: how many messages (fragments of large ones) this process's
     listening port holds until it reads them. With the stock 512, a 0.5 s stall of the
     recorder (a loaded CPU) at an ALOHA's load overflowed it; the overflow is dropped and
     repaired only at the writer's next heartbeat (3 s), so control topics arrived seconds
     late (RESULTS.md "Recorder with stock publishers: the stalls"). 8192 held 1.5 s stalls. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>athena_shm</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
      <port_queue_capacity>8192</port_queue_capacity>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="athena_shm" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>athena_shm</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
