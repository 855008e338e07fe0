# Source this file to confine ROS 2 / Fast DDS to the loopback interface (tests, demo, CI).
# Usage: . launch_scripts/dds_env.sh   [ROS_DOMAIN_ID is randomised unless already set]
_dsmnet_dds_dir="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")" && pwd)"
export FASTRTPS_DEFAULT_PROFILES_FILE="${_dsmnet_dds_dir}/fastdds_loopback.xml"
export FASTDDS_DEFAULT_PROFILES_FILE="${_dsmnet_dds_dir}/fastdds_loopback.xml"
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
# Not LOCALHOST: with LOCALHOST, rmw_fastrtps adds its own transport that binds the external
# interface next to the profile's. With SUBNET the XML profile alone decides, and it says 127.0.0.1.
export ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET
unset ROS_LOCALHOST_ONLY ROS_STATIC_PEERS
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( (RANDOM % 100) + 101 ))}"
unset _dsmnet_dds_dir
