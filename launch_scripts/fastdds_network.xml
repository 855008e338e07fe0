<?xml version="1.0" encoding="UTF-8" ?>
<!--
  dsmnet_ros Fast DDS profile for a real network: the refiner on one host, the odometry stack
  (or dsmnet replay) on another.

  Set two environment variables on each host before starting a ROS 2 process there
  (Fast DDS substitutes ${VAR} in XML profiles):
    DSMNET_DDS_INTERFACE  this host's address on the link between the hosts, e.g. 10.0.0.5
    DSMNET_DDS_PEER       the other host's address on that link, e.g. 10.0.0.7
  and point FASTRTPS_DEFAULT_PROFILES_FILE / FASTDDS_DEFAULT_PROFILES_FILE at this file
  (`. launch_scripts/dds_network_env.sh THIS_ADDR PEER_ADDR` does all of it; README, "DDS").

  - UDPv4 only, on the one interface DSMNET_DDS_INTERFACE (interface allow-list): nothing binds
    or sends on the hosts' other interfaces (Wi-Fi, a second NIC, docker bridges);
  - the built-in transports are disabled, so the allow-list is the whole story; no shared
    memory either: peers are on other hosts, and test/test_cross_host.py proves the UDP path
    (add the loopback profile's SHM transport back for same-host subscribers if you need it);
  - discovery is unicast, to the initial peers DSMNET_DDS_PEER and this host itself (no
    multicast, which many robot networks and switches drop); up to 32 participants per host;
  - socket buffers of 4 MiB, so the refiner's map and window clouds (hundreds of kB, many UDP
    fragments) are not lost in a burst.
  More than two hosts: add one <locator> per host to initialPeersList, or use a Fast DDS
  discovery server.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>dsmnet_udp_network</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
      <maxInitialPeersRange>32</maxInitialPeersRange>
      <interfaceWhiteList>
        <address>${DSMNET_DDS_INTERFACE}</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="dsmnet_network_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>dsmnet_udp_network</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <initialPeersList>
          <locator>
            <udpv4>
              <address>${DSMNET_DDS_PEER}</address>
            </udpv4>
          </locator>
          <locator>
            <udpv4>
              <address>${DSMNET_DDS_INTERFACE}</address>
            </udpv4>
          </locator>
        </initialPeersList>
      </builtin>
    </rtps>
  </participant>
</profiles>
