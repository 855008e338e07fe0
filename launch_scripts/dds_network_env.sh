# Source this file to run ROS 2 / Fast DDS across hosts with launch_scripts/fastdds_network.xml:
#   . launch_scripts/dds_network_env.sh THIS_HOST_ADDR PEER_HOST_ADDR
# e.g. on the GPU host 10.0.0.5:  . launch_scripts/dds_network_env.sh 10.0.0.5 10.0.0.7
#      on the robot   10.0.0.7:  . launch_scripts/dds_network_env.sh 10.0.0.7 10.0.0.5
# Both hosts need the same ROS_DOMAIN_ID (default 0 here, or whatever you export before).
# Source it after launch_scripts/env.sh (or instead of dds_env.sh): it replaces the loopback profile.
if [ "$#" -ne 2 ]; then
  echo "usage: . launch_scripts/dds_network_env.sh THIS_HOST_ADDR PEER_HOST_ADDR" >&2
  return 2 2>/dev/null || exit 2
fi
_dsmnet_dds_dir="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")" && pwd)"
export DSMNET_DDS_INTERFACE="$1"
export DSMNET_DDS_PEER="$2"
export FASTRTPS_DEFAULT_PROFILES_FILE="${_dsmnet_dds_dir}/fastdds_network.xml"
export FASTDDS_DEFAULT_PROFILES_FILE="${_dsmnet_dds_dir}/fastdds_network.xml"
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
# SUBNET: the XML profile alone decides which interface is used (LOCALHOST would add loopback
# transports of rmw_fastrtps' own beside it; see the loopback profile's notes)
export ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET
unset ROS_LOCALHOST_ONLY ROS_STATIC_PEERS
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-0}"
unset _dsmnet_dds_dir
