"""Test-session set-up shared by every level.

Each session talks DDS in a ROS domain of its own, discovered on localhost only, so parallel
runs and other programs on the machine never cross-talk. The variables are set before any
context is created, so nodes started as child processes inherit them."""
import os

import pytest


def pytest_configure(config):
    if 'OMNI_TEST_DOMAIN_ID' not in os.environ:
        # 1..200 keeps Fast DDS ports valid; the pid spreads concurrent sessions apart.
        os.environ['OMNI_TEST_DOMAIN_ID'] = str(1 + os.getpid() % 200)
    os.environ['ROS_DOMAIN_ID'] = os.environ['OMNI_TEST_DOMAIN_ID']
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.setdefault('MPLBACKEND', 'Agg')


@pytest.fixture(scope='session')
def ros_domain_id() -> int:
    return int(os.environ['ROS_DOMAIN_ID'])
