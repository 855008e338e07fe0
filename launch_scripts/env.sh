# Source this file to get the project environment in a shell:
#   . launch_scripts/env.sh
# It activates .venv, sources the colcon install (ament index, PYTHONPATH) and confines DDS to
# loopback. Set DSMNET_NO_LOOPBACK=1 to skip the loopback profile on a real robot network.
# colcon's and venv's setup scripts are not nounset-safe: relax -u while sourcing them.
case $- in *u*) _dsmnet_nounset=1; set +u ;; *) _dsmnet_nounset= ;; esac
_dsmnet_root="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")/.." && pwd)"
# shellcheck disable=SC1091
. "${_dsmnet_root}/.venv/bin/activate"
if [ -f "${_dsmnet_root}/install/setup.bash" ] && [ -n "${BASH_VERSION:-}" ]; then
  # shellcheck disable=SC1091
  . "${_dsmnet_root}/install/setup.bash"
elif [ -f "${_dsmnet_root}/install/setup.sh" ]; then
  COLCON_CURRENT_PREFIX="${_dsmnet_root}/install" . "${_dsmnet_root}/install/setup.sh"
fi
if [ -z "${DSMNET_NO_LOOPBACK:-}" ]; then
  # shellcheck disable=SC1091
  . "${_dsmnet_root}/launch_scripts/dds_env.sh"
fi
unset _dsmnet_root
if [ -n "${_dsmnet_nounset}" ]; then set -u; fi
unset _dsmnet_nounset
