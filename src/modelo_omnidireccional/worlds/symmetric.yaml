# Exactly 4-fold symmetric ring of 16 posts: four posts of the default ring rotated by
# 0, 90, 180 and 270 degrees (signs and swaps only, so the symmetry is exact in floating
# point). From any pose the scan is also the scan of three other poses: a localizer's only
# right answer here is AMBIGUOUS (experiment relocalization).
description: 4-fold symmetric posts; every pose has three twins.
posts:
  diameter: 0.1
  positions:
    - [3.30, 1.36]
    - [3.65, 2.70]
    - [2.14, 3.62]
    - [0.24, 3.70]
    - [-1.36, 3.30]
    - [-2.70, 3.65]
    - [-3.62, 2.14]
    - [-3.70, 0.24]
    - [-3.30, -1.36]
    - [-3.65, -2.70]
    - [-2.14, -3.62]
    - [-0.24, -3.70]
    - [1.36, -3.30]
    - [2.70, -3.65]
    - [3.62, -2.14]
    - [3.70, -0.24]
