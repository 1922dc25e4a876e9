# Source this file to use SLVS from a shell: the venv, the colcon install, loopback-only DDS.
# (`./slvs` does this itself; bootstrap first with scripts/bootstrap.sh.)
_slvs_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
_slvs_venv=${SLVS_VENV:-$_slvs_root/.venv}
if [ -f /opt/ros/jazzy/setup.bash ]; then
    # shellcheck disable=SC1091
    source /opt/ros/jazzy/setup.bash
fi
# shellcheck disable=SC1091
source "$_slvs_venv/bin/activate"
if [ ! -f /opt/ros/jazzy/setup.bash ]; then
    # The wheels keep their ament index in the venv's share/; ament_index_python needs it.
    case ":${AMENT_PREFIX_PATH:-}:" in *":$_slvs_venv:"*) ;; *)
        export AMENT_PREFIX_PATH="$_slvs_venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}";; esac
    case ":${CMAKE_PREFIX_PATH:-}:" in *":$_slvs_venv:"*) ;; *)
        export CMAKE_PREFIX_PATH="$_slvs_venv${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}";; esac
fi
if [ -f "$_slvs_root/install/local_setup.bash" ]; then
    # colcon's scripts read unset variables; relax nounset around them.
    _slvs_u=$(set +o | grep nounset); set +u
    # shellcheck disable=SC1091
    source "$_slvs_root/install/local_setup.bash"
    eval "$_slvs_u"
fi
# Traffic on loopback only (Fast DDS would otherwise multicast on every interface).
export ROS_AUTOMATIC_DISCOVERY_RANGE=${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}
# Large images cross processes through shared memory in one piece (see the profile's
# comment); an FASTRTPS_DEFAULT_PROFILES_FILE set by the user wins, an empty one disables it.
if [ -z "${FASTRTPS_DEFAULT_PROFILES_FILE+set}" ]; then
    if [ "$ROS_AUTOMATIC_DISCOVERY_RANGE" = LOCALHOST ]; then
        export FASTRTPS_DEFAULT_PROFILES_FILE=$_slvs_root/slvs_bringup/config/fastdds_localhost.xml
    else
        export FASTRTPS_DEFAULT_PROFILES_FILE=$_slvs_root/slvs_bringup/config/fastdds_network.xml
    fi
fi
export SLVS_ROOT=$_slvs_root
unset _slvs_root _slvs_venv _slvs_u
