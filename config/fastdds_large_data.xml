<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for LiDAR clouds on one host (ROS 2 Jazzy, rmw_fastrtps_cpp, Fast DDS 2.14): a best-effort
  10 Hz stream of 2.5 MB PointCloud2 messages arrives whole.

  Load it into the DRIVER's process (the writer: that is where it matters) and into the node's:
      export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix lpr_ros)/share/lpr_ros/config/fastdds_large_data.xml
  Fast DDS 2.14 reads FASTRTPS_DEFAULT_PROFILES_FILE only (FASTDDS_DEFAULT_PROFILES_FILE is Fast DDS 3, ROS 2 Kilted
  on). RMW_FASTRTPS_USE_QOS_FROM_XML is not needed: only the participant's transports change, every ROS QoS stays.

  Why: by default Fast DDS gives each participant a 512 KB shared-memory segment, so a 2.5 MB cloud goes out as
  ~40 UDP fragments of 64 KB; with best effort one lost fragment loses the cloud, and the kernel's socket buffers
  (net.core.rmem_default 208 KB) overflow at once. Here the shared-memory segment holds several clouds, so a cloud
  is handed over whole in memory. UDPv4 stays for discovery and for other hosts. ROS_AUTOMATIC_DISCOVERY_RANGE
  (LOCALHOST too) keeps working: rmw_fastrtps only sets the discovery locators and peers, not these transports.

  Measured (python -m lpr_ros.benchmarks.transport): 300 simulated HDL-64 clouds (2.6 MB) published best effort
  at 10 Hz to the node's sensor-data subscription on one host: 63 of 300 arrived with Fast DDS's defaults, 300 of
  300 with this profile (and the node's loop closures equal those of the same detector offline).

  Shared memory lives in /dev/shm: each participant of a process with this profile maps a segment of this size
  (pages are used as written). Docker's default /dev/shm is 64 MB: run containers with `shm-size: 1gb` or
  `ipc: host`. Other hosts are reached over UDP, where large clouds need reliable QoS or big socket buffers
  (sysctl net.core.rmem_max=2147483647 and receiveBufferSize below).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>lpr_shm_large</transport_id>
      <type>SHM</type>
      <!-- 32 MB: the writer's history of clouds (depth 5 of 6 MB OS1-128 clouds, or 10 of 2.5 MB HDL-64 ones) -->
      <segment_size>33554432</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>lpr_udp</transport_id>
      <type>UDPv4</type>
      <!-- what the kernel allows (net.core.rmem_max / wmem_max); larger values are silently capped -->
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="lpr_large_data" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>lpr_shm_large</transport_id>
        <transport_id>lpr_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
