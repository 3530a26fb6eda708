"""cvmljax.run.learning_curve: the nested subsets the heads are refitted on."""

from __future__ import annotations

import numpy as np

from cvmljax.run import ae_latents, learning_curve


def test_subsets_are_nested_disjoint_and_sized_as_the_90_10_split():
    is_val = np.zeros(200, bool)
    is_val[::10] = True  # 180 training rows, 20 validation rows
    lat = ae_latents.Latents(mu=np.zeros((200, 4)), meta={}, info={}, is_val=is_val)
    subsets = list(learning_curve.nested_subsets(lat, [10, 90, 500, 45, 180], seed=0, obj_id=1))
    assert [n for n, _, _ in subsets] == [10, 45, 90]  # sorted; the full 180 and above are not subsets
    previous_train, previous_val = set(), set()
    for n, train, val in subsets:
        assert len(train) == n and len(val) == max(5, -(-n // 9))
        assert not is_val[train].any() and is_val[val].all()
        assert previous_train <= set(train) and previous_val <= set(val)  # nested
        previous_train, previous_val = set(train), set(val)
    again = list(learning_curve.nested_subsets(lat, [10, 45, 90], seed=0, obj_id=1))
    assert all((a[1] == b[1]).all() for a, b in zip(subsets, again))  # seeded
    other = list(learning_curve.nested_subsets(lat, [10], seed=0, obj_id=2))
    assert set(other[0][1]) != set(subsets[0][1])  # per object
