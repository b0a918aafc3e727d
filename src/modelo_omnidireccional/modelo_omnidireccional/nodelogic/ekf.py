"""ekf_node's logic: /posts, /robot/odometry and /landmarks -> /robot/odometry_ekf and /tf
(map -> ekf_frame, or map -> odom), with the initial pose from TF or a parameter, the header
stamps kept exactly, /tf once per stamp, the filter's restart on new parameters and the
counters of the node's whole life. Diagnostics (timer-driven, node clock) stay in the node."""
from __future__ import annotations

import math
from collections import OrderedDict
from typing import NamedTuple, Optional

import numpy as np
import yaml

from ..core.ekf import INVALID, validate_posts
from ..core.errors import ConfigError
from ..core.geometry import compose
from ..core.ekf.timeline import EkfLocalizer
from .messages import (Step, all_finite, odometry_msg, pose2d_of, stamp_msg, stamp_to_seconds,
                       tf_msg)

ODOMETRY_EKF, TF = '/robot/odometry_ekf', '/tf'
COUNTER_KEYS = ('odometry_accepted', 'odometry_refused', 'odometry_late', 'scans_applied',
                'scans_late', 'scans_dropped', 'scans_refused', 'accepted', 'rejected',
                'ambiguous', 'invalid', 'reacquisitions')
STAMPS_KEPT = 512   # header stamps remembered, to publish the filter's stamp exactly


def load_map_file(path: str) -> np.ndarray:
    """Post centres (N, 2) in map [m] from a YAML map file: a list of [x, y] (or [x, y,
    diameter]), or a mapping whose `posts` is such a list or a world file's
    `posts: {positions: [...]}`. ConfigError with the reason otherwise."""
    try:
        with open(path, encoding='utf-8') as f:
            document = yaml.safe_load(f)
    except OSError as error:
        raise ConfigError(f'cannot read {path}: {error.strerror}') from None
    except yaml.YAMLError as error:
        raise ConfigError(f'{path} is not valid YAML: {" ".join(str(error).split())}') from None
    entries = document
    if isinstance(entries, dict):
        entries = entries.get('posts')
        if isinstance(entries, dict):
            entries = entries.get('positions')
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f'{path}: expected a non-empty list of [x, y] (or a world file with '
                          'posts.positions)')
    centres = []
    for index, entry in enumerate(entries):
        if not isinstance(entry, (list, tuple)) or len(entry) not in (2, 3):
            raise ConfigError(f'{path}: post {index} must be [x, y] or [x, y, diameter], '
                              f'got {entry!r}')
        centres.append(entry[:2])
    try:
        return validate_posts(centres)
    except ConfigError as error:
        raise ConfigError(f'{path}: {error}') from None


def fmt_pose(pose) -> str:
    return f'({pose[0]:.4g} m, {pose[1]:.4g} m, {pose[2]:.4g} rad)'


class _Odom(NamedTuple):
    stamp: float
    pose: np.ndarray
    twist: np.ndarray
    twist_msg: object     # the message's TwistWithCovariance, republished as it came


class EkfProcessor:
    """`config` is the node's EkfNodeConfig (replace it when parameters change, then call
    restart_filter if the filter's changed); `tf` a TransformTree; `posts` the map until /posts
    arrives (None: wait for it) and `map_source` where it came from."""

    def __init__(self, config, messages, tf, posts: Optional[np.ndarray] = None,
                 map_source: str = ''):
        self.config = config
        self.messages = messages
        self.tf = tf
        self.posts = posts
        self.map_source = map_source
        self.posts_refused = 0                   # /posts messages refused (empty, NaN, frame)
        self.localizer: Optional[EkfLocalizer] = None
        self.last_odom: Optional[_Odom] = None   # newest accepted odometry
        # Refusals before the filter exists and the counts of previous filters (restarts).
        self._carried = dict.fromkeys(COUNTER_KEYS + ('odometry_waiting',), 0)
        self._last_nis = None
        self._stamps: OrderedDict = OrderedDict()
        self._last_tf_stamp = -math.inf

    # --- counters -------------------------------------------------------------------------------
    def _carry(self, localizer: EkfLocalizer) -> None:
        counters = localizer.counters
        for key in COUNTER_KEYS:
            self._carried[key] += getattr(counters, key)
        if counters.last_nis is not None:
            self._last_nis = counters.last_nis

    def counters(self) -> dict:
        """Counters of the node's whole life: the filter's plus refusals before it started."""
        values = dict(self._carried)
        last_nis = self._last_nis
        if self.localizer is not None:
            counters = self.localizer.counters
            for key in COUNTER_KEYS:
                values[key] += getattr(counters, key)
            if counters.last_nis is not None:
                last_nis = counters.last_nis
        values['last_nis'] = last_nis
        return values

    # --- parameters -----------------------------------------------------------------------------
    def restart_filter(self) -> Step:
        """Restart the filter with config.ekf from its current estimate and covariance (and the
        scale estimates when both filters estimate them); the replay buffer is forgotten."""
        step = Step()
        cfg = self.config
        if self.localizer is None or self.last_odom is None:
            return step
        if cfg.ekf == self.localizer.config:
            step.log('info', f'the filter is unchanged (preset {cfg.preset} fixes those '
                             'parameters)')
            return step
        old = self.localizer
        correction = old.map_to_odom()
        pose = compose(correction, self.last_odom.pose) if correction is not None else old.pose
        covariance = old.covariance
        if old.config.estimate_odometry_scale and cfg.ekf.estimate_odometry_scale:
            # Keep what was learnt about the odometry's scales (and their correlations).
            pose = np.concatenate((pose, old.scales))
            covariance = old.filter.P.copy()
        try:
            new = EkfLocalizer(cfg.ekf, pose, covariance, self.posts)
        except ConfigError as error:
            step.log('error', f'filter not restarted, keeping the previous parameters: {error}')
            return step
        self._carry(old)
        new.on_odometry(self.last_odom.stamp, self.last_odom.pose, self.last_odom.twist)
        self._carried['odometry_accepted'] -= 1    # the anchor is not a new message
        self.localizer = new
        step.log('info', 'filter restarted from its current estimate with the new parameters')
        return step

    # --- inputs ---------------------------------------------------------------------------------
    def on_posts(self, msg) -> Step:
        step = Step()
        cfg = self.config
        keeping = f'keeping the previous map ({len(self.posts)} posts)' \
            if self.posts is not None else 'still no map'
        problem = ''
        if msg.header.frame_id and msg.header.frame_id != cfg.map_frame:
            problem = f'frame {msg.header.frame_id!r}, expected {cfg.map_frame!r}'
        elif not msg.poses:
            problem = 'empty'
        else:
            try:
                posts = validate_posts([[p.position.x, p.position.y] for p in msg.poses])
            except ConfigError as error:
                problem = str(error)
        if problem:
            self.posts_refused += 1
            step.refuse('posts_refused', f'/posts refused: {problem}; {keeping}', throttle=5.0)
            return step
        if self.posts is not None and posts.shape == self.posts.shape \
                and np.array_equal(posts, self.posts):
            self.map_source = '/posts'
            return step
        if self.localizer is not None:
            result = self.localizer.set_map(posts)
            if not result.accepted:      # validated above; kept for safety
                self.posts_refused += 1
                step.refuse('posts_rejected', f'/posts refused: {result.reason}; {keeping}',
                            throttle=5.0)
                return step
        replaced = '' if self.posts is None else f', replacing {len(self.posts)} posts ' \
            f'from {self.map_source}'
        self.posts, self.map_source = posts, '/posts'
        step.log('info', f'map: {len(posts)} posts from /posts{replaced}')
        return step

    def _wrong_frame(self, msg, expected: str, what: str, counter: str, step: Step) -> bool:
        """True (refused, counted) when msg has a frame_id and it is not `expected`."""
        frame = msg.header.frame_id
        if not frame or frame == expected:
            return False
        self._carried[counter] += 1
        step.refuse(f'{what}_frame', f'{what} refused: frame {frame!r}, expected {expected!r}')
        return True

    def on_odometry(self, msg) -> Step:
        step = Step()
        cfg = self.config
        if self._wrong_frame(msg, cfg.odom_frame, 'odometry', 'odometry_refused', step):
            return step
        stamp = stamp_to_seconds(msg.header.stamp)
        pose = pose2d_of(msg.pose.pose)
        t = msg.twist.twist
        twist = np.array([t.linear.x, t.linear.y, t.angular.z])
        if self.localizer is None:
            if not all_finite(pose, twist):
                self._carried['odometry_refused'] += 1
                step.refuse('odometry_non_finite',
                            'odometry refused: pose and twist must be finite')
                return step
            if not self._start(pose, step):
                return step
        result = self.localizer.on_odometry(stamp, pose, twist)
        if not result.accepted:
            step.refuse('odometry_rejected', f'odometry refused: {result.reason}')
            return step
        if self.last_odom is None or stamp > self.last_odom.stamp:
            self.last_odom = _Odom(stamp, pose, twist, msg.twist)
        self._remember(stamp, msg.header.stamp)
        self._publish_estimate(step)
        return step

    def _start(self, odom_pose: np.ndarray, step: Step) -> bool:
        """Create the filter at (map -> odom) o odom_pose, or at initial_pose; False to wait."""
        cfg = self.config
        if cfg.initial_pose_source == 'parameter':
            pose, origin = np.array(cfg.initial_pose), 'parameter initial_pose'
        else:
            found = self.tf.lookup(cfg.map_frame, cfg.odom_frame)
            if found is None:
                self._carried['odometry_waiting'] += 1
                step.log('warn', f'waiting for the initial pose: no transform {cfg.map_frame} -> '
                                 f'{cfg.odom_frame} on /tf or /tf_static yet (initial_pose_source '
                                 'tf); odometry is not used until it arrives',
                         key='waiting', throttle=2.0)
                return False
            pose = compose(found.pose, odom_pose)
            origin = (f'{cfg.map_frame} -> {cfg.odom_frame} ({fmt_pose(found.pose)}) o first '
                      f'odometry ({fmt_pose(odom_pose)})')
        self.localizer = EkfLocalizer(cfg.ekf, pose, posts=self.posts)
        step.log('info', f'filter started at {fmt_pose(self.localizer.pose)} in {cfg.map_frame} '
                         f'from {origin}')
        return True

    def on_landmarks(self, msg) -> Step:
        step = Step()
        cfg = self.config
        if self._wrong_frame(msg, cfg.base_frame, 'landmarks', 'scans_refused', step):
            return step
        if self.localizer is None:
            if self.posts is None:
                self._carried['scans_refused'] += 1
                step.refuse('landmarks_no_map',
                            'landmarks refused: no map of posts yet (/posts or map_file)')
            else:
                self._carried['scans_dropped'] += 1
                step.refuse('landmarks_waiting',
                            'landmarks dropped: the filter waits for its initial pose')
            return step
        detections = np.array([[lm.range, lm.bearing] for lm in msg.landmarks],
                              dtype=float).reshape(-1, 2)
        stamp = stamp_to_seconds(msg.header.stamp)
        result = self.localizer.on_landmarks(stamp, detections)
        if not result.accepted:
            step.refuse('landmarks_rejected', f'landmarks refused: {result.reason}')
            return step
        invalid = [u for u in result.updates if u.status == INVALID]
        if invalid:
            step.refuse('landmarks_invalid', f'{len(invalid)} of {len(detections)} landmarks '
                                             f'refused: {invalid[0].reason}')
        if len(detections):
            self._remember(stamp, msg.header.stamp)
            self._publish_estimate(step)
        return step

    def _remember(self, stamp: float, msg_stamp) -> None:
        self._stamps[stamp] = msg_stamp
        while len(self._stamps) > STAMPS_KEPT:
            self._stamps.popitem(last=False)

    # --- outputs --------------------------------------------------------------------------------
    def _publish_estimate(self, step: Step) -> None:
        cfg, localizer = self.config, self.localizer
        t = localizer.stamp
        stamp = self._stamps.get(t)
        if stamp is None:
            stamp = stamp_msg(self.messages, t)
        pose, covariance = localizer.pose, localizer.covariance
        if not all_finite(pose, covariance):   # the core refuses such states; never publish one
            step.refuse('estimate_non_finite', 'estimate is not finite: not published',
                        level='error')
            return
        odom = odometry_msg(self.messages, stamp, cfg.map_frame, cfg.ekf_frame, pose, covariance)
        if self.last_odom is not None:
            odom.twist = self.last_odom.twist_msg
        step.publish(ODOMETRY_EKF, odom)
        # A late scan corrects an older stamp: /tf waits for a newer one, so TF listeners never
        # see a stamp twice; /robot/odometry_ekf carries every estimate.
        if t > self._last_tf_stamp:
            self._last_tf_stamp = t
            if cfg.publish_map_to_odom:
                step.publish(TF, tf_msg(self.messages, cfg.map_frame, cfg.odom_frame,
                                        localizer.map_to_odom(), stamp))
            else:
                step.publish(TF, tf_msg(self.messages, cfg.map_frame, cfg.ekf_frame, pose, stamp))

