<?xml version="1.0" encoding="UTF-8" ?>
<!--
  dsmnet_ros loopback-only Fast DDS profile.

  Used by every test, the demo and CI: DDS traffic never leaves 127.0.0.1.
  - UDPv4 restricted to the loopback interface, plus shared memory for large clouds;
  - the built-in transports are disabled, so nothing binds the external interfaces;
  - discovery goes to the unicast initial peer 127.0.0.1 (many participant ids).
  On a real robot network do NOT export this profile (see README, "Running on a robot").
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>dsmnet_udp_loopback</transport_id>
      <type>UDPv4</type>
      <maxInitialPeersRange>64</maxInitialPeersRange>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>dsmnet_shm</transport_id>
      <type>SHM</type>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="dsmnet_loopback_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>dsmnet_udp_loopback</transport_id>
        <transport_id>dsmnet_shm</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <initialPeersList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </initialPeersList>
      </builtin>
    </rtps>
  </participant>
</profiles>
