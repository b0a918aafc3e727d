"""The shipped Foxglove layout: well formed, installed, and drawing the system's topics."""
import json
from pathlib import Path

from ament_index_python.packages import get_package_share_directory

LAYOUT = 'omni_view.foxglove.json'
SOURCE = Path(__file__).resolve().parents[2] / 'config' / LAYOUT
WHEELS = [f'/robot/{w}_wheel/cmd_vel' for w in ('front_left', 'front_right', 'rear_left',
                                                 'rear_right')]


def panels(node):
    if isinstance(node, str):
        return [node]
    return panels(node['first']) + panels(node['second'])


def test_every_panel_of_the_mosaic_has_its_configuration():
    layout = json.loads(SOURCE.read_text())
    ids = panels(layout['layout'])
    assert sorted(ids) == sorted(layout['configById'])
    assert {i.split('!')[0] for i in ids} >= {'3D', 'Plot', 'DiagnosticSummary'}


def test_the_3d_panel_is_in_map_with_the_posts_scan_poses_and_covariance():
    config = json.loads(SOURCE.read_text())['configById']['3D!omni3d']
    assert config['followTf'] == 'map'
    topics = config['topics']
    # The poses as PoseWithCovarianceStamped, which every Foxglove-family client draws (some
    # draw no nav_msgs/Odometry).
    assert {'/posts', '/robot/front_laser/scan', '/robot/ground_truth', '/robot/odometry/pose',
            '/ekf/pose'} <= set(topics)
    assert topics['/ekf/pose']['showCovariance'] is True
    assert all(topics[t]['visible'] for t in ('/ekf/pose', '/robot/odometry/pose'))


def test_every_panel_has_its_title_for_both_clients():
    # The Foxglove app reads foxglovePanelTitle, Lichtblick lichtblickPanelTitle.
    for panel, config in json.loads(SOURCE.read_text())['configById'].items():
        assert config['foxglovePanelTitle'] == config['lichtblickPanelTitle'] != '', panel


def test_the_user_script_reads_ros2_times_as_either_client_gives_them():
    # {sec, nsec} in Lichtblick, {sec, nanosec} elsewhere: the script must not assume one.
    script = next(iter(json.loads(SOURCE.read_text())['userNodes'].values()))['sourceCode']
    assert 'stamp.nsec ?? stamp.nanosec' in script
    assert '.header.stamp.nanosec' not in script and '.header.stamp.nsec' not in script


def test_the_plots_show_the_ekf_error_and_the_wheel_commands():
    layout = json.loads(SOURCE.read_text())
    wheel_paths = [p['value'] for p in layout['configById']['Plot!wheels']['paths']]
    assert wheel_paths == [f'{t}.data' for t in WHEELS]
    error_paths = [p['value'] for p in layout['configById']['Plot!ekferror']['paths']]
    script = next(iter(layout['userNodes'].values()))['sourceCode']
    assert all(p.startswith('/studio_script/ekf_error.') for p in error_paths)
    assert '"/studio_script/ekf_error"' in script


def test_the_layout_is_installed_with_the_package():
    installed = Path(get_package_share_directory('modelo_omnidireccional')) / 'config' / LAYOUT
    assert installed.read_text() == SOURCE.read_text()
