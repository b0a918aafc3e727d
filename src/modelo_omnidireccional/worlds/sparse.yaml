# Few landmarks: six posts, irregular (no rotation or mirror maps the layout onto itself),
# around the seed's square inside an 11 m x 10.4 m room (the clutter world's), so that a
# sensor often sees one post or none (experiment robustness). Everything not written here
# is the default (default.yaml).
description: >
  Six posts, irregular, in an 11 m x 10.4 m room, robot starting at (-2, 2) facing +y.
seed: 0

posts:
  diameter: 0.1
  positions:
    - [3.40, -2.20]
    - [2.60, 3.30]
    - [-1.30, 3.60]
    - [-3.60, 0.90]
    - [-2.90, -3.10]
    - [0.90, -3.50]

walls:                 # [x1, y1, x2, y2] [m]: the room
  - [-5.5, -5.2, 5.5, -5.2]
  - [5.5, -5.2, 5.5, 5.2]
  - [5.5, 5.2, -5.5, 5.2]
  - [-5.5, 5.2, -5.5, -5.2]
