# Keyed by a bare node name: read at the root namespace only.
ekf_localizer:
  ros__parameters:
    range_std: 0.01
