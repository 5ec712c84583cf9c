"""The decoded-image cache of QueryCropDataset: the same items as without it, bounded in size."""

import pytest
import torch


@pytest.fixture(scope="module")
def ds_root(tiny_ds):
    return tiny_ds["root"]


def test_cache_gives_the_same_items_and_stays_in_budget(ds_root):
    from mrpe_dr.data.dataset import QueryCropDataset

    plain = QueryCropDataset(ds_root, "train_pbr", train=True, seed=3)
    cached = QueryCropDataset(ds_root, "train_pbr", train=True, seed=3, cache_mb=100)
    n = len(plain)
    for rep in range(2):  # the second pass is served from the cache
        for i in range(n):
            a, b = plain[(i, rep)], cached[(i, rep)]
            for k in a:
                assert torch.equal(a[k], b[k]), (i, k)
    images = {(it["scene_id"], it["im_id"]) for it in plain.items}
    assert len(cached._cache) == len(images)
    one = next(iter(cached._cache.values())).nbytes
    # a budget of two images keeps the two most recent ones
    small = QueryCropDataset(ds_root, "train_pbr", train=True, cache_mb=2.5 * one / 2 ** 20)
    for i in range(n):
        small[i]
    assert len(small._cache) == min(2, len(images)) and small._cache_bytes <= 2.5 * one
    last = (small.items[n - 1]["scene_id"], small.items[n - 1]["im_id"])
    assert list(small._cache)[-1] == last
    off = QueryCropDataset(ds_root, "train_pbr", train=True)
    off[0]
    assert not getattr(off, "_cache", {})
