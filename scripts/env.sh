# shellcheck shell=bash
# Environment for every process of this project that starts DDS (nodes, tests, tools).
# Source it, do not run it:   source scripts/env.sh
#
#   ROS_AUTOMATIC_DISCOVERY_RANGE            LOCALHOST: discovery stays on this machine's
#                                            loopback (tests, CI); FJ_DISCOVERY_RANGE=SUBNET
#                                            (or OFF, with ROS_STATIC_PEERS) switches it for a
#                                            deployment on several hosts (docs/deployment.md)
#   RMW_IMPLEMENTATION=rmw_fastrtps_cpp      the middleware requirements/jazzy.txt installs
#   FASTDDS_BUILTIN_TRANSPORTS=UDPv4         unless set: UDP, not shared memory, whose port of
#                                            a SIGKILLed peer stalls the others' writers; acts
#                                            with SUBNET only (under LOCALHOST rmw_fastrtps
#                                            sets shared memory + UDP itself: docs/failures.md)
#   FASTRTPS_DEFAULT_PROFILES_FILE           under LOCALHOST without ROS_STATIC_PEERS, unless
#                                            set: the loopback profile (fj_control/config/
#                                            fastdds_loopback.xml), which puts the data on UDP
#                                            there; removed otherwise, your own profile is kept
#   ROS_DOMAIN_ID                            FJ_DOMAIN_ID if set, else derived from this
#                                            shell's process id (1..100), so that concurrent
#                                            sessions on one machine do not see each other
#   PATH                                     <venv>/bin first (venv: FJ_VENV or <repo>/.venv)
#
# Works when sourced from bash or zsh; from another shell set FJ_ROOT to the repository first.

if [ -n "${BASH_VERSION:-}" ]; then
    _fj_env_file="${BASH_SOURCE[0]}"
elif [ -n "${ZSH_VERSION:-}" ]; then
    # shellcheck disable=SC2296
    _fj_env_file="${(%):-%x}"
else
    _fj_env_file="${FJ_ROOT:-.}/scripts/env.sh"
fi
FJ_ROOT="$(cd "$(dirname "$_fj_env_file")/.." && pwd)"
export FJ_ROOT
unset _fj_env_file

case "${FJ_DISCOVERY_RANGE:-LOCALHOST}" in
    LOCALHOST|SUBNET|OFF|SYSTEM_DEFAULT)
        export ROS_AUTOMATIC_DISCOVERY_RANGE="${FJ_DISCOVERY_RANGE:-LOCALHOST}" ;;
    *)
        echo "scripts/env.sh: FJ_DISCOVERY_RANGE must be LOCALHOST, SUBNET, OFF or" \
             "SYSTEM_DEFAULT, got '$FJ_DISCOVERY_RANGE'" >&2
        return 1 ;;
esac
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
export FASTDDS_BUILTIN_TRANSPORTS="${FASTDDS_BUILTIN_TRANSPORTS:-UDPv4}"
# The same rule as fj_control.config.graph.transport_environment.
if [ "$ROS_AUTOMATIC_DISCOVERY_RANGE" = LOCALHOST ] && [ -z "${ROS_STATIC_PEERS:-}" ]; then
    if [ -z "${FASTRTPS_DEFAULT_PROFILES_FILE:-}" ]; then
        export FASTRTPS_DEFAULT_PROFILES_FILE="$FJ_ROOT/fj_control/config/fastdds_loopback.xml"
    fi
else
    case "${FASTRTPS_DEFAULT_PROFILES_FILE:-}" in
        */fastdds_loopback.xml) unset FASTRTPS_DEFAULT_PROFILES_FILE ;;
    esac
fi

if [ -n "${FJ_DOMAIN_ID:-}" ]; then
    case "$FJ_DOMAIN_ID" in
        *[!0-9]*) _fj_valid=0 ;;
        *) if [ "$FJ_DOMAIN_ID" -le 101 ]; then _fj_valid=1; else _fj_valid=0; fi ;;
    esac
    if [ "$_fj_valid" = 0 ]; then
        unset _fj_valid
        echo "scripts/env.sh: FJ_DOMAIN_ID must be an integer 0..101, got '$FJ_DOMAIN_ID'" >&2
        return 1
    fi
    unset _fj_valid
    ROS_DOMAIN_ID="$FJ_DOMAIN_ID"
else
    ROS_DOMAIN_ID=$(( $$ % 100 + 1 ))
fi
export ROS_DOMAIN_ID

_fj_venv_bin="${FJ_VENV:-$FJ_ROOT/.venv}/bin"
case ":$PATH:" in
    *":$_fj_venv_bin:"*) ;;
    *) PATH="$_fj_venv_bin:$PATH" ;;
esac
export PATH
unset _fj_venv_bin
