"""The shipped layout in a real Foxglove-family client: Lichtblick's web app in headless
Chromium, driven by Playwright, connected to `./omni up --view` (the REP-105 tree) and to
`./omni view BAG --loop`. It checks what the panels show, not only that they load: the panel
titles, points in the EKF error plot (the user script compiles and runs), the 3D panel without
a missing-transform error, and, across a bag's loop, the transforms kept.

Where Chromium, Playwright or the Lichtblick build is missing (CI has none of them), every test
here is skipped with the reason. Chromium: Debian's `chromium` (or $OMNI_CHROMIUM); Playwright:
`pip install playwright` anywhere importable, never part of the project's lock; Lichtblick: a
static build (its web app) in $OMNI_LICHTBLICK_DIR, by default ../shared/viewer/lichtblick next
to the repository. Screenshots of the panels are kept in the test's temporary directory.
"""
from __future__ import annotations

import functools
import http.server
import importlib.util
import json
import os
import re
import shutil
import socket
import sys
import threading
import time
import urllib.parse
from pathlib import Path

import numpy as np
import pytest

from .test_up import needs_every_node, omni_up, spawn  # noqa: F401

pytestmark = [pytest.mark.system, pytest.mark.ros]

PACKAGE_DIR = Path(__file__).resolve().parents[2]
LAYOUT = PACKAGE_DIR / 'config' / 'omni_view.foxglove.json'
REPOSITORY = PACKAGE_DIR.parents[1]
LICHTBLICK = Path(os.environ.get('OMNI_LICHTBLICK_DIR',
                                 REPOSITORY.parent / 'shared' / 'viewer' / 'lichtblick'))
CHROMIUM = shutil.which(os.environ.get('OMNI_CHROMIUM', 'chromium'))
TITLES = ('map', 'EKF error', 'wheel commands')
# What the 3D panel says (its settings errors, also logged as console warnings when added) when
# a frame of the system's tree cannot reach map.
MISSING = re.compile(r'Missing transform from frame <(front_laser|base_link|odom|base_link_ekf)>')
# Rows of the 3D panel's settings tree that are the system's (a topic of the layout that the
# data source does not have may carry its own error: not ours to judge here).
SYSTEM_ROW = re.compile(r'front_laser|/posts|/ekf/pose|/robot/odometry/pose|Transforms|'
                        r'/trajectory_waypoints')
DATA_WAIT = 120.0   # [s] bounded wall-time wait for the first data in the app (loaded machine)


def _why_not() -> str | None:
    if importlib.util.find_spec('playwright') is None:
        return 'playwright is not importable here (pip install playwright, outside the lock)'
    if CHROMIUM is None:
        return 'no Chromium here (apt-get install chromium, or OMNI_CHROMIUM)'
    if not (LICHTBLICK / 'index.html').is_file():
        return f'no Lichtblick web build at {LICHTBLICK} (OMNI_LICHTBLICK_DIR)'
    return None


needs_client = pytest.mark.skipif(_why_not() is not None, reason=_why_not() or '')


def free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def client_layout(tmp_path: Path) -> Path:
    """The shipped layout, its plots without the floating legend (so the plot's coloured pixels
    are its lines); nothing else changed."""
    layout = json.loads(LAYOUT.read_text())
    for panel, config in layout['configById'].items():
        if panel.startswith('Plot!'):
            config['showLegend'] = False
    path = tmp_path / LAYOUT.name
    path.write_text(json.dumps(layout))
    return path


class App:
    """Lichtblick and the layout served over HTTP on a free port (a thread of this process)."""

    def __init__(self, layout: Path):
        layout_bytes = layout.read_bytes()

        class Handler(http.server.SimpleHTTPRequestHandler):
            def do_GET(self):
                if self.path.split('?')[0] == '/' + LAYOUT.name:
                    self.send_response(200)
                    self.send_header('Content-Type', 'application/json')
                    self.send_header('Content-Length', str(len(layout_bytes)))
                    self.end_headers()
                    self.wfile.write(layout_bytes)
                    return
                super().do_GET()

            def log_message(self, *args):
                pass

        self.server = http.server.ThreadingHTTPServer(
            ('127.0.0.1', 0), functools.partial(Handler, directory=str(LICHTBLICK)))
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def url(self, ws_port: int) -> str:
        query = urllib.parse.urlencode({
            'ds': 'foxglove-websocket', 'ds.url': f'ws://127.0.0.1:{ws_port}',
            'layoutUrl': f'http://127.0.0.1:{self.port}/{LAYOUT.name}'})
        return f'http://127.0.0.1:{self.port}/?{query}'

    def close(self):
        self.server.shutdown()
        self.server.server_close()


class Browser:
    """Headless Chromium (software GL) on the app; the console kept with wall times."""

    def __init__(self, url: str):
        from playwright.sync_api import sync_playwright
        self.console: list[tuple[float, str]] = []
        self._playwright = sync_playwright().start()
        self.browser = self._playwright.chromium.launch(
            executable_path=CHROMIUM, headless=True,
            args=['--no-sandbox', '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
                  '--ignore-gpu-blocklist'])
        self.page = self.browser.new_context(viewport={'width': 1280, 'height': 800}).new_page()
        self.page.set_default_timeout(180_000)
        self.page.on('console', lambda m: self.console.append((time.monotonic(), m.text)))
        self.page.on('pageerror', lambda e: self.console.append((time.monotonic(),
                                                                 f'PAGEERROR {e}')))
        self.page.goto(url, wait_until='load')

    def wait_for_text(self, text: str, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.page.inner_text('body'):
                return True
            self.page.wait_for_timeout(1000)
        return False

    def panel(self, panel_id: str):
        return self.page.locator(f'[data-testid="panel-mouseenter-container {panel_id}"]')

    def title(self, panel_id: str) -> str:
        return self.panel(panel_id).locator('header').first.inner_text().strip()

    def shot(self, panel_id: str, path: Path) -> np.ndarray:
        """A screenshot of one panel, as an (h, w, 3) array."""
        from PIL import Image
        self.panel(panel_id).screenshot(path=str(path))
        return np.asarray(Image.open(path).convert('RGB')).astype(int)

    def alerts(self) -> str:
        tab = self.page.get_by_role('tab', name='Alerts')
        tab.first.click()
        self.page.wait_for_timeout(1000)
        return self.page.locator('[data-testid="sidebar-left"]').inner_text()

    def missing_since(self, since: float) -> list[str]:
        """Missing-transform errors the 3D panel added since then (it logs each when added)."""
        return [text for t, text in self.console if t >= since and MISSING.search(text)]

    def errors_3d(self) -> list[str]:
        """The 3D panel's settings-tree rows that carry an error now (the panel selected)."""
        self.panel('3D!omni3d').locator('header').first.click()
        self.page.wait_for_timeout(1500)
        return self.page.evaluate('''() => {
            const side = document.querySelector('[data-testid="sidebar-left"]');
            const rows = [];
            for (const icon of side.querySelectorAll('svg[class*="colorError"]')) {
                let row = icon;
                while (row && !(row.className && String(row.className).includes('nodeHeader')))
                    row = row.parentElement;
                rows.push((row || icon.parentElement).innerText.trim());
            }
            return rows; }''')

    def close(self):
        self.browser.close()
        self._playwright.stop()


def coloured_pixels(image: np.ndarray) -> int:
    """Pixels of a saturated colour: the plot's lines (its grid, axes and text are grey)."""
    return int(((image.max(axis=2) - image.min(axis=2)) > 80).sum())


@pytest.fixture
def client(tmp_path):
    opened = []

    def open_client(ws_port: int) -> Browser:
        app = App(client_layout(tmp_path))
        opened.append(app)
        browser = Browser(app.url(ws_port))
        opened.append(browser)
        return browser

    yield open_client
    for thing in reversed(opened):
        thing.close()


def wait_for_port(port: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(('127.0.0.1', port)) == 0:
                return True
        time.sleep(0.2)
    return False


@needs_client
@needs_every_node
def test_the_layout_shows_titles_the_ekf_error_and_a_complete_tree_live(
        spawn, client, tmp_path):  # noqa: F811
    port = free_port()
    proc = spawn(omni_up('--map-to-odom', 'ekf', '--pose-source', 'ekf', '--view',
                         '--view-port', str(port)))
    assert wait_for_port(port, 60.0), 'the viewer did not start'
    browser = client(port)
    # The EKF's diagnostics reach their panel: the data flows.
    assert browser.wait_for_text('tracking', DATA_WAIT), browser.page.inner_text('body')
    settled = time.monotonic() + 15.0
    browser.page.wait_for_timeout(25_000)   # history for the plots, 20 Hz poses meanwhile
    assert proc.poll() is None
    assert {panel: browser.title(panel) for panel in ('3D!omni3d', 'Plot!ekferror',
                                                      'Plot!wheels')} == dict(
        zip(('3D!omni3d', 'Plot!ekferror', 'Plot!wheels'), TITLES))
    error_plot = browser.shot('Plot!ekferror', tmp_path / 'ekf_error.png')
    browser.shot('3D!omni3d', tmp_path / 'map.png')
    # The script compiled and ran: its two series are drawn (an empty plot has grey only).
    assert coloured_pixels(error_plot) > 300, coloured_pixels(error_plot)
    errors = browser.errors_3d()
    print(f'panels: {tmp_path}; 3D settings errors: {errors}')
    assert not [row for row in errors if SYSTEM_ROW.search(row)], errors
    assert browser.missing_since(settled) == []
    alerts = browser.alerts()
    assert 'nanosec' not in alerts and 'compile' not in alerts.lower(), alerts


def write_loop_bag(path: Path, seconds: float = 4.0) -> None:
    """A small bag of the system's tree: /tf_static (map -> odom, base_link -> front_laser) and
    /posts once at the start, odom -> base_link at 20 Hz, a scan of the first post at 10 Hz."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from modelo_omnidireccional.nodelogic.messages import (RosbagsMessages, set_pose, stamp_msg,
                                                           tf_msg)
    from modelo_omnidireccional.offline import bags
    store = bags.typestore()
    make = RosbagsMessages(store)
    t0 = 1_000_000_000
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        def connection(topic, msgtype):
            return writer.add_connection(topic, msgtype, typestore=store)

        def write(conn, msgtype, t_ns, message):
            writer.write(conn, t_ns, bags.serialize(store, message, msgtype))
        tf_t, posts_t = 'tf2_msgs/msg/TFMessage', 'geometry_msgs/msg/PoseArray'
        scan_t = 'sensor_msgs/msg/LaserScan'
        static, tf = connection('/tf_static', tf_t), connection('/tf', tf_t)
        posts, scan = connection('/posts', posts_t), connection('/robot/front_laser/scan', scan_t)
        zero = stamp_msg(make, t0 * 1e-9)
        tree = tf_msg(make, 'map', 'odom', (-2.0, 2.0, np.pi / 2), zero)
        tree.transforms = list(tree.transforms) + list(
            tf_msg(make, 'base_link', 'front_laser', (0.2736, 0.0, 0.0), zero).transforms)
        write(static, tf_t, t0, tree)
        array = make.new(posts_t)
        array.header.frame_id, array.header.stamp = 'map', zero
        pose = make.new('geometry_msgs/msg/Pose')
        set_pose(pose, (-1.0, 2.0, 0.0))
        array.poses = [pose]
        write(posts, posts_t, t0, array)
        for k in range(int(seconds * 20)):
            t = t0 + k * 50_000_000
            stamp = stamp_msg(make, t * 1e-9)
            write(tf, tf_t, t, tf_msg(make, 'odom', 'base_link', (0.0, 0.02 * k, 0.0), stamp))
            if k % 2 == 0:
                message = make.new(scan_t)
                message.header.frame_id, message.header.stamp = 'front_laser', stamp
                message.angle_min, message.angle_max = -0.5, 0.5
                message.angle_increment = 0.01
                message.range_min, message.range_max = 0.02, 5.6
                message.ranges = np.full(101, 1.0, dtype=np.float32)
                write(scan, scan_t, t, message)


@needs_client
def test_a_looping_bag_keeps_the_3d_panels_transforms_after_each_loop(
        spawn, client, tmp_path):  # noqa: F811
    bag = tmp_path / 'bag'
    write_loop_bag(bag)
    port = free_port()
    proc = spawn([sys.executable, '-m', 'modelo_omnidireccional.cli', 'view', str(bag),
                  '--loop', '--port', str(port)])
    assert wait_for_port(port, 60.0), 'the viewer did not start'
    browser = client(port)
    # The page is up once the 3D panel logs (its first warnings: no frames yet).
    deadline = time.monotonic() + DATA_WAIT
    while time.monotonic() < deadline and not browser.console:
        browser.page.wait_for_timeout(500)
    assert browser.console, 'the app logged nothing'
    first_loop = time.monotonic() + 6.0     # 4 s of bag, played from the first subscription
    browser.page.wait_for_timeout(16_000)   # three loops or more
    assert proc.poll() is None
    errors = browser.errors_3d()
    browser.shot('3D!omni3d', tmp_path / 'map.png')
    print(f'panels: {tmp_path}; 3D settings errors: {errors}; added since the first loop: '
          f'{browser.missing_since(first_loop)}')
    assert not [row for row in errors if SYSTEM_ROW.search(row)], errors
