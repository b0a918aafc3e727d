# Landmarks closer together than a camera-like sensor's noise: seven clusters of two or
# three posts 0.19-0.22 m apart (centre to centre; 0.1 m posts, so 0.09-0.12 m gaps) and two
# single posts, 19 in all, placed irregularly (no rotation or mirror maps the layout onto
# itself) around the seed's square inside a 12 m x 10 m room. A range/bearing sensor with
# 0.15 m range noise cannot tell a cluster's posts apart by range; a localizer must not
# pick one by chance (experiment robustness; test_landmark_sensor.py checks the spacing).
# Everything not written here is the default (default.yaml).
description: >
  Seven clusters of 2-3 posts 0.19-0.22 m apart and two single posts (19) in a 12 m x 10 m
  room, irregular, robot starting at (-2, 2) facing +y.
seed: 0

posts:
  diameter: 0.1
  positions:
    - [4.20, 2.90]     # cluster A (3)
    - [4.38, 2.96]
    - [4.24, 3.10]
    - [-3.90, 3.30]    # cluster B (2)
    - [-3.70, 3.36]
    - [-4.60, -0.70]   # cluster C (3)
    - [-4.52, -0.52]
    - [-4.71, -0.55]
    - [-2.10, -3.80]   # cluster D (2)
    - [-1.93, -3.88]
    - [1.60, -3.50]    # cluster E (2)
    - [1.81, -3.45]
    - [4.70, -1.60]    # cluster F (3)
    - [4.66, -1.82]
    - [4.86, -1.74]
    - [0.30, 3.90]     # cluster G (2)
    - [0.52, 3.94]
    - [-0.90, 4.10]    # single
    - [3.20, -3.90]    # single

walls:                 # [x1, y1, x2, y2] [m]: the room
  - [-6.0, -5.0, 6.0, -5.0]
  - [6.0, -5.0, 6.0, 5.0]
  - [6.0, 5.0, -6.0, 5.0]
  - [-6.0, 5.0, -6.0, -5.0]
