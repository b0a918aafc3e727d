# A harder world for the post detector and the EKF: the default posts and start pose, plus
# a room of walls, wall corners, a square pillar and distractor cylinders (0.3 m and
# 0.2 m: not posts, so a detector must reject them by size) placed 0.45-0.6 m from posts.
# Everything not written here is the default (default.yaml).
description: >
  Default posts inside an 11 m x 10.4 m room, with an L-shaped corner, an oblique wall,
  a 0.4 m square pillar and five distractor cylinders near posts.
seed: 0

posts:
  diameter: 0.1
  positions:
    - [3.10, -2.57]
    - [3.26, -1.14]
    - [3.30, 1.36]
    - [3.65, 2.70]
    - [2.14, 3.62]
    - [0.24, 3.70]
    - [-1.08, 3.18]
    - [-2.77, 3.01]
    - [-3.38, 2.00]
    - [-3.58, 1.08]
    - [-3.47, -1.30]
    - [-3.48, -2.61]
    - [-2.58, -3.64]
    - [-1.07, -3.48]
    - [1.31, -3.58]
    - [3.07, -3.57]

cylinders:                       # [x, y, diameter] [m]
  - [3.72, -0.82, 0.3]           # 0.54 m from post 1
  - [0.62, 4.08, 0.3]            # 0.54 m from post 5
  - [-4.02, 0.72, 0.3]           # 0.57 m from post 9
  - [-0.62, -3.86, 0.3]          # 0.59 m from post 13
  - [3.62, 1.70, 0.2]            # 0.47 m from post 2

walls:                           # [x1, y1, x2, y2] [m]
  - [-5.5, -5.2, 5.5, -5.2]      # room
  - [5.5, -5.2, 5.5, 5.2]
  - [5.5, 5.2, -5.5, 5.2]
  - [-5.5, 5.2, -5.5, -5.2]
  - [4.0, -4.4, 4.8, -4.4]       # L-shaped corner
  - [4.8, -4.4, 4.8, -3.6]
  - [-4.8, 3.6, -3.9, 4.5]       # oblique wall
  - [4.3, 4.0, 4.7, 4.0]         # 0.4 m square pillar
  - [4.7, 4.0, 4.7, 4.4]
  - [4.7, 4.4, 4.3, 4.4]
  - [4.3, 4.4, 4.3, 4.0]
