"""The memory benchmark's instruments (bench/memory.py): what it counts as held by the EKF
node, and the map the world does not have that keeps the localizer LOST."""
import math

import numpy as np

from modelo_omnidireccional.bench.memory import random_map, retained_size
from modelo_omnidireccional.sim import DEFAULT_POSTS


class Holder:
    def __init__(self, *items):
        self.items = list(items)


def test_retained_size_counts_array_data_once_and_leaves_shared_objects_out():
    empty = retained_size(Holder())
    array = np.zeros(100_000)                          # 800 kB of data
    one = retained_size(Holder(array))
    assert 800_000 <= one - empty <= 800_000 + 1_000
    assert retained_size(Holder(array, array)) - one < 100      # the same array once
    cycle = Holder()
    cycle.items.append(cycle)
    assert retained_size(cycle) < 1_000                           # a cycle ends
    assert retained_size(Holder(np, math, Holder)) - empty < 200  # modules, classes: shared


def test_random_map_has_the_worlds_count_spread_and_none_of_its_posts():
    posts = np.array(DEFAULT_POSTS, dtype=float)
    for seed in range(10):
        fake = random_map(posts, seed)
        assert fake.shape == posts.shape
        gaps = np.hypot(*(fake[:, None, :] - fake[None, :, :]).transpose(2, 0, 1))
        assert gaps[~np.eye(len(fake), dtype=bool)].min() >= 0.5
        assert np.hypot(*(fake[:, None, :] - posts[None, :, :]).transpose(2, 0, 1)).min() >= 0.5
        assert np.all(fake >= posts.min(axis=0)) and np.all(fake <= posts.max(axis=0))
    assert not np.array_equal(random_map(posts, 0), random_map(posts, 1))
    np.testing.assert_array_equal(random_map(posts, 3), random_map(posts, 3))
