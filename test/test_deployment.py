"""
Several hosts: the discovery switches of docs/deployment.md, on two emulated hosts.

The two "hosts" are two network namespaces (``unshare``, unprivileged through a user
namespace) joined by a veth link, 10.0.0.1 and 10.0.0.2, each with its own loopback and its
own /dev/shm (Fast DDS's shared-memory transport would otherwise join them behind the
network's back): nothing of the real network is touched, and nothing is shared but the link.
A talker on one host and a listener on the other (test/peer_probe.py) show which settings
let them find each other:

- LOCALHOST (the scripts' default, tests and CI): the hosts do not see each other;
- LOCALHOST with ROS_STATIC_PEERS naming the other host (on one side is enough): found
  through the static peer, with automatic discovery still on localhost only;
- SUBNET: found by multicast over the link;
- OFF: not found even with static peers (ROS 2's definition: static peers connect only
  where the range is not OFF, and rmw_fastrtps caps an OFF participant at itself;
  docs/deployment.md).

Plus the one variable that switches the scripts (scripts/env.sh, fj-run) for a deployment.
"""

import os
from pathlib import Path
import shutil
import subprocess
import sys

import pytest

from fj_control.config.graph import LOOPBACK_PROFILE, transport_environment
from fj_control.tools.cli.run import child_environment

ROOT = Path(__file__).resolve().parents[1]
PROBE = Path(__file__).with_name('peer_probe.py')
#: Found cases meet in about a second on this link; a listener that has heard nothing for
#: this long (well over twice that) is taken as not found.
LISTEN_S = 4.0

HOST_B = """mount -t tmpfs tmpfs /dev/shm
ip link set lo up
for i in $(seq 200); do ip link show vB >/dev/null 2>&1 && break; sleep 0.025; done
ip addr add 10.0.0.2/24 dev vB && ip link set vB up
ROS_STATIC_PEERS="$PEERS_B" "$PYTHON" "$PROBE" listen "$LISTEN_S"
"""
HOST_A = """mount -t tmpfs tmpfs /dev/shm
ip link set lo up
ip link add vA type veth peer name vB
ip addr add 10.0.0.1/24 dev vA && ip link set vA up
unshare -nm sh "$HOST_B" & inner=$!
sleep 0.2
ip link set vB netns "$inner"
ROS_STATIC_PEERS="$PEERS_A" "$PYTHON" "$PROBE" talk "$LISTEN_S" & talker=$!
wait "$inner"; code=$?
kill "$talker" 2>/dev/null; wait "$talker" 2>/dev/null
exit "$code"
"""


def _namespaces_available() -> bool:
    if shutil.which('unshare') is None or shutil.which('ip') is None:
        return False
    probe = subprocess.run(['unshare', '-rnm', 'sh', '-c', 'ip link add vA type veth peer '
                            'name vB'], capture_output=True, timeout=10, check=False)
    return probe.returncode == 0


@pytest.fixture(scope='module')
def two_hosts(tmp_path_factory, ros_env):
    if not _namespaces_available():
        pytest.skip('no unprivileged user and network namespaces here (unshare -rnm)')
    work = tmp_path_factory.mktemp('hosts')
    (work / 'host_a.sh').write_text(HOST_A)
    (work / 'host_b.sh').write_text(HOST_B)

    def run(discovery_range, peers_a='', peers_b=''):
        env = dict(ros_env, ROS_AUTOMATIC_DISCOVERY_RANGE=discovery_range, PEERS_A=peers_a,
                   PEERS_B=peers_b, PYTHON=sys.executable, PROBE=str(PROBE),
                   LISTEN_S=str(LISTEN_S), HOST_B=str(work / 'host_b.sh'))
        env.pop('ROS_STATIC_PEERS', None)
        # Static peers or another range: transport_environment would drop the loopback profile
        # (the peers set inside the hosts' scripts, out of its sight).
        env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
        done = subprocess.run(['unshare', '-rnm', 'sh', str(work / 'host_a.sh')], env=env,
                              capture_output=True, text=True, timeout=60, check=False)
        assert done.returncode in (0, 3), (done.returncode, done.stdout, done.stderr)
        return done.returncode == 0

    return run


@pytest.mark.parametrize('discovery_range, peers_a, peers_b, found', [
    ('LOCALHOST', '', '', False),
    ('LOCALHOST', '10.0.0.2', '10.0.0.1', True),
    ('LOCALHOST', '10.0.0.2', '', True),
    ('SUBNET', '', '', True),
    ('OFF', '10.0.0.2', '10.0.0.1', False),
])
def test_which_settings_let_two_hosts_find_each_other(two_hosts, discovery_range, peers_a,
                                                       peers_b, found):
    assert two_hosts(discovery_range, peers_a, peers_b) is found


# --- the one switch ---------------------------------------------------------------------------

def test_fj_run_keeps_localhost_unless_the_deployment_switch_is_set():
    base = {k: v for k, v in os.environ.items() if k != 'FJ_DISCOVERY_RANGE'}
    assert child_environment(base)['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    # a caller's own range does not leak into the graph: only the switch changes it
    assert child_environment(dict(base, ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET'))[
        'ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    env = child_environment(dict(base, FJ_DISCOVERY_RANGE='SUBNET',
                                 ROS_STATIC_PEERS='10.0.0.2'))
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SUBNET'
    assert env['ROS_STATIC_PEERS'] == '10.0.0.2'


def test_the_graph_runs_on_udp_unless_the_environment_chooses_a_transport():
    # docs/failures.md: a SIGKILLed peer's shared-memory port stalls the surviving writers.
    base = {k: v for k, v in os.environ.items() if k != 'FASTDDS_BUILTIN_TRANSPORTS'}
    assert child_environment(base)['FASTDDS_BUILTIN_TRANSPORTS'] == 'UDPv4'
    assert child_environment(dict(base, FASTDDS_BUILTIN_TRANSPORTS='SHM'))[
        'FASTDDS_BUILTIN_TRANSPORTS'] == 'SHM'
    env = {'PATH': os.environ['PATH'], 'HOME': os.environ.get('HOME', '/tmp')}
    shell = ['bash', '-c', 'source scripts/env.sh && echo "$FASTDDS_BUILTIN_TRANSPORTS"']
    done = subprocess.run(shell, cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=10, check=True)
    assert done.stdout.strip() == 'UDPv4'
    done = subprocess.run(shell, cwd=ROOT, env=dict(env, FASTDDS_BUILTIN_TRANSPORTS='SHM'),
                          capture_output=True, text=True, timeout=10, check=True)
    assert done.stdout.strip() == 'SHM'


def test_localhost_gets_the_loopback_profile_and_another_range_loses_it():
    base = {k: v for k, v in os.environ.items() if k != 'FASTRTPS_DEFAULT_PROFILES_FILE'}
    local = transport_environment(dict(base, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'))
    assert local['FASTRTPS_DEFAULT_PROFILES_FILE'] == str(LOOPBACK_PROFILE)
    assert LOOPBACK_PROFILE.is_file()
    own = transport_environment(dict(base, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                                     FASTRTPS_DEFAULT_PROFILES_FILE='/etc/mine.xml'))
    assert own['FASTRTPS_DEFAULT_PROFILES_FILE'] == '/etc/mine.xml'
    # a deployment's data must leave the host: the loopback locator goes, a user's stays
    subnet = transport_environment(dict(local, ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET'))
    assert 'FASTRTPS_DEFAULT_PROFILES_FILE' not in subnet
    assert transport_environment(dict(own, ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET'))[
        'FASTRTPS_DEFAULT_PROFILES_FILE'] == '/etc/mine.xml'
    assert 'FASTRTPS_DEFAULT_PROFILES_FILE' not in child_environment(
        dict(local, FJ_DISCOVERY_RANGE='SUBNET'))
    assert 'FASTRTPS_DEFAULT_PROFILES_FILE' not in transport_environment(
        dict(local, ROS_STATIC_PEERS='10.0.0.2'))
    env = {'PATH': os.environ['PATH'], 'HOME': os.environ.get('HOME', '/tmp')}
    shell = ['bash', '-c', 'source scripts/env.sh && echo "[$FASTRTPS_DEFAULT_PROFILES_FILE]" '
             '&& FJ_DISCOVERY_RANGE=SUBNET && source scripts/env.sh && '
             'echo "[$FASTRTPS_DEFAULT_PROFILES_FILE]"']
    done = subprocess.run(shell, cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=10, check=True)
    assert done.stdout.split() == [f'[{LOOPBACK_PROFILE}]', '[]']


#: One host in its own network namespace and /dev/shm: a talker at about 400 Hz and a
#: counting listener, and the namespace's own count of received UDP datagrams around them.
ONE_HOST = """mount -t tmpfs tmpfs /dev/shm
ip link set lo up
udp_in() { awk '/^Udp:/ { getline; print $2; exit }' /proc/net/snmp; }
before=$(udp_in)
"$PYTHON" "$PROBE" talk 3 0.002 & talker=$!
"$PYTHON" "$PROBE" count 3
wait "$talker"
echo "udp $(( $(udp_in) - before ))"
"""


@pytest.mark.parametrize('profile', [True, False], ids=['loopback_profile', 'no_profile'])
def test_under_localhost_the_data_goes_over_udp_with_the_loopback_profile_only(
        tmp_path, ros_env, profile):
    # Without the profile rmw_fastrtps puts the data on shared memory (only discovery on
    # UDP, docs/failures.md has the counts); with it every message is at least one datagram.
    if not _namespaces_available():
        pytest.skip('no unprivileged user and network namespaces here (unshare -rnm)')
    script = tmp_path / 'one_host.sh'
    script.write_text(ONE_HOST)
    env = dict(ros_env, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHON=sys.executable,
               PROBE=str(PROBE))
    env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
    if profile:
        transport_environment(env)
    done = subprocess.run(['unshare', '-rnm', 'sh', str(script)], env=env,
                          capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 0, (done.stdout, done.stderr)
    words = done.stdout.split()
    received, datagrams = int(words[words.index('received') + 1]), int(words[-1])
    assert received > 300, done.stdout
    if profile:
        assert datagrams >= received, done.stdout
    else:
        assert datagrams < received / 2, done.stdout


@pytest.mark.parametrize('switch, expected', [('', 'LOCALHOST'), ('SUBNET', 'SUBNET'),
                                              ('OFF', 'OFF'), ('subnet', None)])
def test_env_sh_sets_the_range_from_the_switch(switch, expected):
    env = {'PATH': os.environ['PATH'], 'HOME': os.environ.get('HOME', '/tmp')}
    if switch:
        env['FJ_DISCOVERY_RANGE'] = switch
    done = subprocess.run(['bash', '-c', 'source scripts/env.sh && '
                           'echo "$ROS_AUTOMATIC_DISCOVERY_RANGE"'], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=10, check=False)
    if expected is None:
        assert done.returncode != 0 and 'FJ_DISCOVERY_RANGE' in done.stderr
    else:
        assert done.returncode == 0 and done.stdout.strip() == expected, done.stderr
