# shellcheck shell=bash
# Source this file (do not execute it) to get the wirebonder_ff environment:
#   source scripts/env.sh
# - activates .venv at the repository root (created by scripts/setup.sh),
# - AMENT_PREFIX_PATH: the venv prefix (the ros-* wheels register their packages there)
#   and install/wirebonder_ff (the colcon install of this package),
# - DDS hygiene: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a ROS_DOMAIN_ID of its own
#   (a caller's ROS_DOMAIN_ID is kept; otherwise a random one in 1..101).
# PYTHONPATH is left alone on purpose: `pip install -e .` makes the venv import the
# package from the source tree, so the executables in install/ always run the current code.

_wbff_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

if [ ! -x "${_wbff_root}/.venv/bin/python" ]; then
    echo "env.sh: ${_wbff_root}/.venv is missing; run: bash scripts/setup.sh" >&2
    unset _wbff_root
    return 1 2>/dev/null || exit 1
fi

# shellcheck disable=SC1091
. "${_wbff_root}/.venv/bin/activate"

_wbff_prepend_ament() {
    case ":${AMENT_PREFIX_PATH:-}:" in
        *":$1:"*) ;;
        *) AMENT_PREFIX_PATH="$1${AMENT_PREFIX_PATH:+:${AMENT_PREFIX_PATH}}" ;;
    esac
}
_wbff_prepend_ament "${VIRTUAL_ENV}"
_wbff_prepend_ament "${_wbff_root}/install/wirebonder_ff"
export AMENT_PREFIX_PATH
unset -f _wbff_prepend_ament

export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
if [ -z "${ROS_DOMAIN_ID:-}" ]; then
    ROS_DOMAIN_ID=$(( (RANDOM % 101) + 1 ))
fi
export ROS_DOMAIN_ID
export WIREBONDER_FF_ROOT="${_wbff_root}"
unset _wbff_root
