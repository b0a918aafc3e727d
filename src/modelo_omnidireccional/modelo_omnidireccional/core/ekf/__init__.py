"""The landmark EKF on the planar pose of the robot in map, written like the textbook (and like
filterpy's ExtendedKalmanFilter: x, P, F, Q, H, R, S, K, y), and the localizer around it:

    config.py            EkfConfig, every parameter of the filter and of its time handling
    models.py            f, F, h, H and the process noise, each written once
    association.py       one detection's post (chi^2-gated nearest neighbour, or the seed's L1)
    joint.py             the scan's joint association with clutter (the default), close posts
    filter.py            LandmarkEkf: predict, update (Joseph form), a scan's updates
    adaptive.py          the factor on Q learned from the scans (odometry noisier than Q)
    timeline.py          Timeline: the inputs once, in stamp order (late ones rewind), fed to
                         Tracks (a filter checkpointed per input); EkfLocalizer, the plain
                         filter, is a timeline with one track
    search/              the global search from one scan, and the models it shares with the
                         bank: visibility (what should be visible; the sensor's window
                         learned from its detections), scoring, the pair index
    hypotheses.py        the bank of pose hypotheses (tracks of one timeline), the evidence
                         against each (CUSUM)
    status.py            the status (LOCALIZED, DEGRADED, ...): pure functions, each decision
                         once
    global_localizer.py  GlobalLocalizer: initialization, relocalization, the status applied
    localization.py      Localization: the one interface the EKF node's logic calls, with the
                         global layer or the plain filter behind it; counts every input once

State x = (x [m], y [m], theta [rad]) of base_link in map (REP 105), theta in (-pi, pi].

Motion (one model for both controls): a body-frame increment delta = (dx [m], dy [m],
dtheta [rad]), expressed in base_link at the start of the step, is composed onto the pose,

    f(x, delta) = x + [dx cos(th) - dy sin(th),  dx sin(th) + dy cos(th),  dtheta]
    F = df/dx   = [[1, 0, -dx sin(th) - dy cos(th)],
                   [0, 1,  dx cos(th) - dy sin(th)],
                   [0, 0,  1]]

which is the seed's Euler model with delta = (vx, vy, w) * dt (velocity control) and also
the exact SE(2) composition x (+) delta when delta is the odometry pose increment.

Measurement of a post p (map) from the pose, in base_link:

    h(x) = (rho, atan2(dy, dx) - th),  (dx, dy) = p - (x, y),  rho = |(dx, dy)|
    H    = [[-dx/rho,   -dy/rho,    0],
            [ dy/rho^2, -dx/rho^2, -1]]

Odometry scale estimation (``estimate_odometry_scale``, default on): the state is augmented
with the odometry's systematic scale factors s = (s_x, s_y, s_theta) (ground truth /
odometry, body frame), x = (x, y, theta, s_x, s_y, s_theta), and the motion composes the
scaled increment, f(x, delta) = pose (+) (s_x dx, s_y dy, s_theta dtheta), s unchanged but
for a small random walk (scale_noise_density). A slip that is a fixed fraction of the
distance grows linearly with it, which a random-walk Q (sigma ~ sqrt(distance)) cannot
describe; with s in the state the error it leaves is the random part only, and the
filter's uncertainty about s makes P grow with the square of the distance driven without a
post, as the error does. F is then 6x6 (blocks below), H is padded with zeros for s, and
the node publishes the (x, y, theta) block.

    F_pose,s = [[c dx, -s dy, 0], [s dx, c dy, 0], [0, 0, dtheta]]  (c, s: cos, sin theta)

Seed baseline (``EkfConfig.seed()``): Q = diag(0.05^2, 0.05^2, (2 deg)^2) per odometry step,
R = diag(0.1^2, (5 deg)^2), association by min |d range| + |d bearing| (no gate),
sequential updates, Sigma0 = 0.01 I.
"""
from .association import (ACCEPTED, AMBIGUOUS_POST, INVALID, REJECTED, Association,  # noqa: F401
                          chi2_threshold_2dof)
from .config import (ASSOCIATIONS, MEASUREMENT_NOISE_SOURCES, MOTION_MODELS,  # noqa: F401
                     PROCESS_NOISE_MODELS, SCAN_TIMINGS, EkfConfig)
from .filter import (LandmarkEkf, PredictResult, UpdateResult, positive_definite,  # noqa: F401
                     validate_posts)
from .models import (MIN_POST_DISTANCE, body_to_map_noise, measurement_jacobian,  # noqa: F401
                     measurement_model, motion_jacobian, motion_model, scaled_motion_jacobian,
                     scaled_motion_model, velocity_increment)
