"""Test-session set-up shared by every level.

Each session talks DDS in a ROS domain of its own, discovered on localhost only, so parallel
runs and other programs on the machine never cross-talk; with the suite spread over processes
(`make test`: pytest-xdist), each worker has a domain of its own too. The variables are set
before any context is created, so nodes started as child processes inherit them."""
import os

import pytest


def pytest_configure(config):
    if 'OMNI_TEST_DOMAIN_ID' not in os.environ:
        # 1..200 keeps Fast DDS ports valid; the pid spreads concurrent sessions apart.
        os.environ['OMNI_TEST_DOMAIN_ID'] = str(1 + os.getpid() % 200)
    domain = int(os.environ['OMNI_TEST_DOMAIN_ID'])
    worker = os.environ.get('PYTEST_XDIST_WORKER', '')    # 'gw0', 'gw1', ... in a worker
    if worker.startswith('gw') and worker[2:].isdigit():
        # The workers inherit the session's domain: each moves to the next ones, in 1..200.
        domain = 1 + (domain + int(worker[2:])) % 200
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.setdefault('MPLBACKEND', 'Agg')


@pytest.fixture(scope='session')
def ros_domain_id() -> int:
    return int(os.environ['ROS_DOMAIN_ID'])
