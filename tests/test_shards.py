"""The shard format: memory-mapped read-back, lazy indexing, seeded per-object splits, refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cvmljax.core import atomic
from cvmljax.data import shards


def _meta(n, obj_id, start=0):
    meta = {}
    for name, (shape, dtype) in shards.META_FIELDS.items():
        meta[name] = np.zeros((n, *shape), dtype)
    meta["obj_id"][:] = obj_id
    meta["im_id"][:] = np.arange(start, start + n)
    meta["crop_scale"][:] = 1.5
    return meta


def _write_folder(folder, obj_id, counts, size=8, with_targets=True, seed=0, with_masks=False):
    """A shard folder written the way prep writes one: shards, then the manifest; with_masks:
    also masks and 4 background patches (a manifest from before masks has neither key).
    Returns (crops, targets, masks), None where absent."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    crops_all, targets_all, masks_all, start = [], [], [], 0
    for i, n in enumerate(counts):
        crops = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
        targets = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8) if with_targets else None
        masks = rng.integers(0, 256, (n, size, size), dtype=np.uint8) if with_masks else None
        shards.write_shard(folder, i, crops, targets, _meta(n, obj_id, start), {"skips": {}}, masks=masks)
        crops_all.append(crops)
        targets_all.append(targets)
        masks_all.append(masks)
        start += n
    manifest = {
        "format_version": shards.FORMAT_VERSION,
        "image_size": size,
        "has_targets": with_targets,
        "obj_id": obj_id,
        "shards": [{"index": i, "count": n} for i, n in enumerate(counts)],
    }
    if with_masks:
        shards.write_backgrounds(folder, rng.integers(0, 256, (4, size, size, 3), dtype=np.uint8))
        manifest.update(has_masks=True, backgrounds=4)
    atomic.write_json(folder / shards.MANIFEST, manifest, tmp_name=shards.tmp_name(folder / shards.MANIFEST))
    crops = np.concatenate(crops_all)
    targets = np.concatenate(targets_all) if with_targets else None
    masks = np.concatenate(masks_all) if with_masks else None
    return crops, targets, masks


def test_read_back_is_memory_mapped_and_exact(tmp_path):
    crops, targets, _ = _write_folder(tmp_path / "a", 1, [5, 5, 3])
    s = shards.open_shards(tmp_path / "a")
    assert len(s) == 13 and s.crops.shape == (13, 8, 8, 3) and s.image_size == 8
    assert all(isinstance(p, np.memmap) for p in s.crops.parts + s.targets.parts)
    np.testing.assert_array_equal(np.asarray(s.crops), crops)
    np.testing.assert_array_equal(np.asarray(s.targets), targets)
    assert s.meta["im_id"].tolist() == list(range(13))
    assert s.meta["cam_R_m2c"].shape == (13, 3, 3)
    assert not list(tmp_path.glob("a/.tmp-*"))


def test_lazy_indexing_matches_numpy(tmp_path):
    crops, _, _ = _write_folder(tmp_path / "a", 1, [4, 4, 2], with_targets=False)
    lazy = shards.open_shards(tmp_path / "a").crops
    idx = np.array([9, 0, 4, 3, 9, -1])
    np.testing.assert_array_equal(lazy[idx], crops[idx])
    np.testing.assert_array_equal(lazy[2:7], crops[2:7])
    np.testing.assert_array_equal(lazy[::3], crops[::3])
    np.testing.assert_array_equal(lazy[5], crops[5])
    np.testing.assert_array_equal(lazy[idx.reshape(2, 3)], crops[idx.reshape(2, 3)])
    np.testing.assert_array_equal(lazy[idx, 1:3, :, 0], crops[idx, 1:3, :, 0])
    mask = np.arange(10) % 3 == 0
    np.testing.assert_array_equal(lazy[mask], crops[mask])
    with pytest.raises(IndexError):
        lazy[np.array([10])]


def test_split_is_seeded_disjoint_and_per_object(tmp_path):
    _write_folder(tmp_path / "a", 1, [40, 10], with_targets=False)
    _write_folder(tmp_path / "b", 5, [20], with_targets=False, seed=1)
    a, b = shards.open_shards(tmp_path / "a"), shards.open_shards(tmp_path / "b")
    train, val = a.split(seed=3)
    assert len(val) == 5 and len(train) == 45
    assert not set(train) & set(val) and set(train) | set(val) == set(range(50))
    again = a.split(seed=3)
    np.testing.assert_array_equal(again[0], train)
    assert not np.array_equal(a.split(seed=4)[1], val)

    both = shards.combine([a, b])
    assert len(both) == 70 and both.manifest["parts"][1]["obj_id"] == 5
    train2, val2 = both.split(seed=3)
    # Object 1's split is the same alone and combined; object 5 keeps 10 % too.
    np.testing.assert_array_equal(val2[val2 < 50], val)
    assert (val2 >= 50).sum() == 2
    np.testing.assert_array_equal(both.crops[val2[-1]], b.crops[val2[-1] - 50])
    assert both.targets is None


def test_refuses_unfinished_and_mismatched_folders(tmp_path):
    folder = tmp_path / "a"
    _write_folder(folder, 1, [3, 3])
    (folder / shards.MANIFEST).unlink()
    atomic.write_json(folder / shards.PLAN, {"format_version": 1}, tmp_name=shards.tmp_name(folder / shards.PLAN))
    with pytest.raises(shards.ShardFormatError, match="not finished"):
        shards.open_shards(folder)

    _write_folder(folder, 1, [3, 3])
    manifest = json.loads((folder / shards.MANIFEST).read_text())
    (folder / shards.MANIFEST).write_text(json.dumps({**manifest, "format_version": 99}))
    with pytest.raises(shards.ShardFormatError, match="format_version"):
        shards.open_shards(folder)

    (folder / shards.MANIFEST).write_text(json.dumps({**manifest, "image_size": 16}))
    with pytest.raises(shards.ShardFormatError, match="expected uint8"):
        shards.open_shards(folder)

    (folder / shards.MANIFEST).write_text(json.dumps(manifest))
    (folder / "shard_00001.targets.npy").unlink()
    with pytest.raises(shards.ShardFormatError, match="missing"):
        shards.open_shards(folder)
    assert not shards.shard_finished(folder, 1, with_targets=True)
    assert shards.shard_finished(folder, 0, with_targets=True)


def test_combine_refuses_mixed_sizes(tmp_path):
    _write_folder(tmp_path / "a", 1, [3], size=8)
    _write_folder(tmp_path / "b", 2, [3], size=16)
    with pytest.raises(shards.ShardFormatError, match="image sizes"):
        shards.combine([shards.open_shards(tmp_path / "a"), shards.open_shards(tmp_path / "b")])


def test_remove_temporaries(tmp_path):
    (tmp_path / ".tmp-host-123-shard_00000.crops.npy").write_bytes(b"half")
    (tmp_path / ".tmp-other-7-shard_00001.meta.npz").write_bytes(b"half")
    (tmp_path / "shard_00000.json").write_text("{}")
    assert shards.remove_temporaries(tmp_path, stems=["shard_00000"]) == 1
    assert shards.remove_temporaries(tmp_path) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["shard_00000.json"]


def test_no_pickle_in_shard_files(tmp_path):
    _write_folder(tmp_path / "a", 1, [2])
    with np.load(tmp_path / "a" / "shard_00000.meta.npz", allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)


def test_find_shard_dirs(tmp_path):
    for obj in (5, 1):
        _write_folder(shards.shard_dir(tmp_path, "lm", "train_pbr", obj, 8), obj, [2])
    shards.shard_dir(tmp_path, "lm", "train_pbr", 7, 8).mkdir(parents=True)  # unfinished
    found = shards.find_shard_dirs(tmp_path, "lm", "train_pbr", 8)
    assert found == [shards.shard_dir(tmp_path, "lm", "train_pbr", o, 8) for o in (1, 5)]
    assert shards.find_shard_dirs(tmp_path, "lm", "train_pbr", 8, obj_ids=[5]) == found[1:]
    with pytest.raises(shards.ShardFormatError, match="obj_000007"):
        shards.find_shard_dirs(tmp_path, "lm", "train_pbr", 8, obj_ids=[7])


def test_shards_with_masks_read_back_and_old_ones_still_load(tmp_path):
    _, _, masks = _write_folder(tmp_path / "new", 1, [3, 2], with_masks=True)
    s = shards.open_shards(tmp_path / "new")
    np.testing.assert_array_equal(np.asarray(s.masks), masks)
    assert s.backgrounds.shape == (4, 8, 8, 3)
    assert json.loads((tmp_path / "new" / "shard_00000.json").read_text())["has_masks"] is True
    assert _write_folder(tmp_path / "old", 1, [3, 2])[2] is None
    old = shards.open_shards(tmp_path / "old")
    assert old.masks is None and old.backgrounds is None and len(old) == 5
    both = shards.combine([s, shards.open_shards(tmp_path / "new")])
    assert both.masks.shape == (10, 8, 8) and both.backgrounds.shape == (8, 8, 8, 3)
    assert shards.combine([s, old]).masks is None  # masked everywhere or nowhere
    (tmp_path / "new" / shards.BACKGROUNDS).unlink()
    with pytest.raises(shards.ShardFormatError, match="backgrounds.npy: listed in manifest.json but missing"):
        shards.open_shards(tmp_path / "new")
