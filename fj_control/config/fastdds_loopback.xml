<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of fj's processes under ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (tests, CI,
  fj-run and fj-bench on one machine), set through FASTRTPS_DEFAULT_PROFILES_FILE unless the
  environment names a profile of its own (fj_control.config.graph.transport_environment,
  scripts/env.sh).

  Under LOCALHOST rmw_fastrtps installs shared memory and UDPv4 itself, so
  FASTDDS_BUILTIN_TRANSPORTS changes nothing, and a SIGKILLed peer's shared-memory port then
  stalls the surviving writers. Announcing one default unicast locator, UDPv4 on the loopback
  address (its port computed from the domain and participant id, as by default), puts every
  reader's and writer's data on UDP: a dead peer's UDP port only drops what is sent to it.
  Discovery is rmw_fastrtps's own (loopback, initial peer 127.0.0.1). docs/failures.md.

  Every writer (rmw_fastrtps applies the default data_writer profile, then the ROS QoS) sends
  a HEARTBEAT every 100 ms instead of Fast DDS's default 3 s: a reliable reader that missed
  samples (a recorder whose UDP socket overflowed) asks for them on a heartbeat, and holds
  back every later sample until they are repaired, so the period bounds how long its
  delivery can stall. docs/recording.md, "A stalled recorder".
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <participant profile_name="fj_loopback_udp" is_default_profile="true">
      <rtps>
        <defaultUnicastLocatorList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </defaultUnicastLocatorList>
      </rtps>
    </participant>
    <data_writer profile_name="fj_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod>
          <sec>0</sec>
          <nanosec>100000000</nanosec>
        </heartbeatPeriod>
      </times>
    </data_writer>
  </profiles>
</dds>
