"""The pair index: every pair of map posts sorted by distance, built once per map."""
from __future__ import annotations

import numpy as np


class PairIndex:
    """Every unordered pair (i, j), i < j, of map posts, sorted by distance D_ij [m], with
    the direction phi_ij = atan2(M_j - M_i) [rad] and the midpoint, for candidate poses."""

    def __init__(self, posts):
        posts = np.asarray(posts, dtype=float)
        i, j = np.triu_indices(len(posts), 1)
        delta = posts[j] - posts[i]
        distance = np.hypot(delta[:, 0], delta[:, 1])
        order = np.argsort(distance, kind='stable')
        self.posts = posts
        self.first, self.second = i[order], j[order]
        self.distance = distance[order]
        self.direction = np.arctan2(delta[order, 1], delta[order, 0])
        self.midpoint = 0.5 * (posts[self.first] + posts[self.second])

    def __len__(self) -> int:
        return self.distance.size

    def within(self, low, high):
        """(start, stop) index arrays: pairs start[k]:stop[k] have low[k] <= D <= high[k]."""
        return (np.searchsorted(self.distance, low, side='left'),
                np.searchsorted(self.distance, high, side='right'))
