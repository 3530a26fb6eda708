"""cvmljax.pose.refine: the mesh refinement on rendered images with known poses (real pyrender renders
of a built-in object over a textured background; the refinement itself is NumPy and OpenCV)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cvmljax.bopkit import metrics
from cvmljax.core import geometry
from cvmljax.pose import refine

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
W, H = 640, 480


def _rotation(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    R = cv2.Rodrigues(axis / np.linalg.norm(axis) * rng.uniform(0.3, 2.5))[0]
    return R


@pytest.fixture(scope="module")
def scenes():
    """Renders of the built-in drill at known poses over a smooth random background, with its
    mesh and visible boxes: (images, poses, boxes, mesh)."""
    from data_prep import objects
    from data_prep.render import Renderer, mask_bbox

    drill = objects.builtin_objects(["drill"])[0]
    renderer = Renderer({drill.obj_id: drill.mesh})
    mesh = refine.make_mesh(drill.obj_id, drill.mesh.vertices, objects.mesh_diameter(drill.mesh.vertices))
    rng = np.random.default_rng(0)
    out = []
    for seed in range(4):
        R = _rotation(seed)
        t = np.array([rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(700, 1000)])
        fg = renderer.render_target(drill.obj_id, R, t, K, W, H)
        mask = renderer.object_mask(drill.obj_id, R, t, K, W, H).mask
        noise = rng.integers(0, 256, (H // 24, W // 24, 3)).astype(np.uint8)  # a cluttered, not a noisy, backdrop
        background = cv2.resize(noise, (W, H), interpolation=cv2.INTER_CUBIC)
        image = np.where(mask[:, :, None] > 0, fg, background).astype(np.uint8)
        out.append((image, R, t, np.asarray(mask_bbox(mask), np.float64), mask))
    return out, mesh


def _perturbed(t, factor):
    return t * factor  # along the centre ray: the centre stays, the depth moves


def test_refined_depth_recovers_a_perturbed_depth_within_one_percent(scenes):
    cases, mesh = scenes
    for image, R, t, box, _ in cases:
        for factor in (0.9, 1.1):
            r = refine.refine_pose(image, box, K, mesh, R[None], _perturbed(t, factor))
            assert abs(r.t[2] - t[2]) / t[2] < 0.01, (factor, r.t, t)
            assert r.score >= r.start_score


def _half_hidden(image, mask, side: int, colour):
    """The image with a flat board over one half of the object (0 right, 1 left, 2 bottom,
    3 top) and the visible part's mask."""
    ys, xs = np.nonzero(mask)
    out, visible = image.copy(), mask.copy()
    if side < 2:
        cut = int(np.median(xs))
        span = slice(cut, xs.max() + 20) if side == 0 else slice(max(xs.min() - 20, 0), cut)
        out[:, span], visible[:, span] = colour, 0
    else:
        cut = int(np.median(ys))
        span = slice(cut, ys.max() + 20) if side == 2 else slice(max(ys.min() - 20, 0), cut)
        out[span], visible[span] = colour, 0
    return out, visible


def test_an_occluder_over_half_the_object_rarely_pulls_the_depth_further_off(scenes):
    """Half of the object behind a board, from each side, the start 10 % too near or too far,
    the box the visible part's. Measured: 4 of these 32 trials end further off than they
    started (the drill seen end-on with only its barrel visible fits a smaller, farther pose
    too); the rest recover the depth, most to within a few percent."""
    from data_prep.render import mask_bbox

    cases, mesh = scenes
    rng = np.random.default_rng(3)
    errors = []
    for image, R, t, _, mask in cases:
        for side in range(4):
            hidden, visible = _half_hidden(image, mask, side, rng.integers(60, 200, 3))
            box = np.asarray(mask_bbox(visible), np.float64)
            for factor in (0.9, 1.1):
                r = refine.refine_pose(hidden, box, K, mesh, R[None], _perturbed(t, factor))
                errors.append(abs(r.t[2] - t[2]) / t[2])
    errors = np.array(errors)
    assert np.sum(errors > 0.1) <= 4, np.round(errors, 3)
    assert np.median(errors) < 0.03, np.round(errors, 3)


def test_the_fit_is_best_at_the_true_pose_on_a_grid_around_it(scenes):
    cases, mesh = scenes
    config = refine.RefineConfig()
    for image, R, t, box, _ in cases[:2]:
        window = refine.refinement_window(box, mesh, R, t, K, config)
        maps = refine.edge_maps(image, window, K, config)
        best = refine.pose_cost(mesh, R, t, maps, config)
        centre = geometry.centre_from_translation(t, K)
        for dz in (-0.04, -0.02, 0.02, 0.04):
            for du in (-4.0, 0.0, 4.0):
                t_off = geometry.translation_from_centre_depth(centre + [du, -du], t[2] * (1 + dz), K)
                assert refine.pose_cost(mesh, R, t_off, maps, config) > best
        for axis in range(3):
            for deg in (-10.0, 10.0):
                tilted = cv2.Rodrigues(np.eye(3)[axis] * np.radians(deg))[0] @ R
                assert refine.pose_cost(mesh, tilted, t, maps, config) > best


def _bilinear(D, u, v):
    S = D.shape[0]
    u, v = min(max(u, 0.0), S - 1.001), min(max(v, 0.0), S - 1.001)
    x, y = int(u), int(v)
    fx, fy = u - x, v - y
    return (1 - fy) * ((1 - fx) * D[y, x] + fx * D[y, x + 1]) + fy * ((1 - fx) * D[y + 1, x] + fx * D[y + 1, x + 1])


def _cost_read_point_by_point(line, maps, scale, shift, config, exact):
    """The cost of one candidate as method.md states it, one outline point at a time: the
    distance to the nearest edge of the point's orientation (bilinear, bilinear at the nearest
    point of a grid fine_read_factor times finer, or nearest pixel), capped; the cap outside the
    window or the visible box; plus the box term."""
    S, tau, m, b = config.window_size, config.truncate_px, config.box_margin_px, maps.box_window
    centre = line.centre_2 + shift
    total = 0.0
    for p, k in zip(line.points_Mx2, line.bins_M):
        u, v = np.float32(centre + np.float32(scale) * (p - line.centre_2).astype(np.float32))
        if not (0 <= u <= S - 1 and 0 <= v <= S - 1) or not (b[0] - m <= u <= b[2] + m and b[1] - m <= v <= b[3] + m):
            total += tau
            continue
        D = maps.distance_BxSxS[k]
        U = config.fine_read_factor
        if exact and U:
            # The fine grid's point j lies at (j + 0.5) / U - 0.5 window px; its map is the capped one's bilinear.
            u, v = ((np.rint((np.array([u, v]) + 0.5) * U - 0.5) + 0.5) / U - 0.5).tolist()
            d = _bilinear(np.minimum(D, tau), u, v)
        elif exact:
            d = _bilinear(D, u, v)
        else:
            d = D[min(int(np.rint(v)), S - 1), min(int(np.rint(u)), S - 1)]
        total += min(float(d), tau)
    rel = line.points_Mx2 - line.centre_2
    lo, hi = centre + scale * rel.min(axis=0), centre + scale * rel.max(axis=0)
    overhang = np.maximum(lo - b[:2] - 1, 0).sum() + np.maximum(b[2:] - hi - 1, 0).sum()
    return total / len(line.points_Mx2) + config.box_weight * overhang


def test_the_searched_grid_costs_each_candidate_as_read_point_by_point(scenes):
    """The search reads a whole grid of depths and shifts at once (a point's column from its
    scale and x shift, its row from its scale and y shift): each candidate's cost, in the grid's
    order, is the one read point by point."""
    import dataclasses

    cases, mesh = scenes
    config = refine.RefineConfig()
    image, R, t, box, _ = cases[1]
    window = refine.refinement_window(box, mesh, R, t, K, config)
    maps = refine.edge_maps(image, window, K, config)
    k = config.window_size / window[2]
    box_window = np.array([k * (box[0] - window[0]), k * (box[1] - window[1]), k * (box[0] + box[2] - window[0]), 0.0])
    box_window[3] = k * (box[1] + box[3] - window[1]) - 6.0  # a box that cuts the outline's bottom off
    maps = dataclasses.replace(maps, box_window=box_window)
    line = refine.outline(mesh, R, t * 1.04, maps, config)
    scales, shifts_x, shifts_y = np.array([0.93, 1.0, 1.06]), np.array([-5.5, 0.0, 2.25, 70.0]), np.array([-3.0, 1.5])
    bilinear = dataclasses.replace(config, fine_read_factor=0)
    for exact, reading in ((True, config), (True, bilinear), (False, config)):
        costs = refine._costs(line, maps, scales, shifts_x, shifts_y, reading, exact=exact)
        assert costs.shape == (3 * 4 * 2,)
        expected = [
            _cost_read_point_by_point(line, maps, s, np.array([dx, dy]), reading, exact)
            for s in scales
            for dx in shifts_x
            for dy in shifts_y
        ]
        np.testing.assert_allclose(costs, expected, rtol=1e-5, atol=1e-5)
    # The fine reads stay within half a fine pixel's step of the bilinear ones (distances change
    # by at most ~1 px per px), the cap's rounding aside.
    fine = refine._costs(line, maps, scales, shifts_x, shifts_y, config)
    exact = refine._costs(line, maps, scales, shifts_x, shifts_y, bilinear)
    assert np.max(np.abs(fine - exact)) < 1.5 / config.fine_read_factor
    other = refine.RefineConfig(truncate_px=6.0)
    with pytest.raises(refine.RefineError, match="truncate_px"):
        refine._costs(line, maps, scales, shifts_x, shifts_y, other, exact=False)
    coarser = dataclasses.replace(config, fine_read_factor=3)  # maps made for another factor are refused
    with pytest.raises(refine.RefineError, match="fine_read_factor 3"):
        refine._costs(line, maps, scales, shifts_x, shifts_y, coarser)


def test_refinement_never_scores_worse_than_its_start_and_ranks_hypotheses(scenes):
    cases, mesh = scenes
    image, R, t, box, _ = cases[0]
    wrong = _rotation(99)
    r = refine.refine_pose(image, box, K, mesh, np.stack([wrong, R]), _perturbed(t, 1.05))
    assert r.hypothesis == 1 and r.score >= r.start_score
    assert geometry_angle(r.R, R) < 3.0
    # A start already at the truth: the fit may only improve on it.
    exact = refine.refine_pose(image, box, K, mesh, R[None], t)
    assert exact.score >= exact.start_score
    # Nothing to align with (a flat image): the start comes back unchanged.
    flat = np.full_like(image, 128)
    kept = refine.refine_pose(flat, box, K, mesh, R[None], _perturbed(t, 1.05))
    np.testing.assert_array_equal(kept.t, _perturbed(t, 1.05))
    np.testing.assert_array_equal(kept.R, R)


def geometry_angle(Ra, Rb) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


def test_mesh_in_other_units_or_missing_is_a_one_line_error(tmp_path):
    import trimesh

    box = trimesh.creation.box(extents=(60.0, 60.0, 40.0))
    (tmp_path / "obj_000001.ply").write_bytes(trimesh.exchange.ply.export_ply(box))
    meshes = refine.load_meshes(tmp_path, {1: 95.0})
    assert meshes[1].diameter == 95.0
    for scale in (10.0, 1000.0, 0.001):
        with pytest.raises(refine.RefineError, match=r"obj_000001.ply: the mesh spans .* another unit"):
            refine.load_meshes(tmp_path, {1: 95.0 * scale})
    with pytest.raises(refine.RefineError, match=r"obj_000002.ply: no mesh for obj_id 2"):
        refine.load_meshes(tmp_path, {1: 95.0, 2: 50.0})
    with pytest.raises(refine.RefineError, match="no such mesh folder"):
        refine.load_meshes(tmp_path / "nope", {1: 95.0})


def test_config_overrides_name_the_bad_field():
    cfg = refine.with_overrides(refine.RefineConfig(), "refine.depth_steps=21", "refine.rotation_steps_deg=4,2")
    assert cfg.depth_steps == 21 and cfg.rotation_steps_deg == (4.0, 2.0)
    with pytest.raises(refine.RefineError, match=r"unknown field refine.depth \(known: "):
        refine.with_overrides(refine.RefineConfig(), "refine.depth=3")
    with pytest.raises(refine.RefineError, match="refine.depth_steps: expected int"):
        refine.with_overrides(refine.RefineConfig(), "refine.depth_steps=many")
    with pytest.raises(refine.RefineError, match=r"unknown section 'heads' \(known: refine\)"):
        refine.with_overrides(refine.RefineConfig(), "heads.depth_steps=3")
    with pytest.raises(refine.RefineError, match="turned_hypotheses >= 1"):
        refine.with_overrides(refine.RefineConfig(), "refine.turned_hypotheses=0")
    with pytest.raises(refine.RefineError, match="fine_read_factor"):
        refine.with_overrides(refine.RefineConfig(), "refine.fine_read_factor=-1")


def test_turning_more_hypotheses_never_fits_worse(scenes):
    """The local rotation search run from the best k refitted hypotheses keeps the best of them:
    it holds the one that the search from the best alone returns, so its fit is never worse; nor
    does the winner's polish make it worse."""
    cases, mesh = scenes
    rng = np.random.default_rng(5)
    for image, R, t, box, _ in cases[:2]:
        starts = np.stack([cv2.Rodrigues(rng.normal(size=3) * 0.2)[0] @ R for _ in range(4)])
        one, three, polished = (
            refine.refine_pose(image, box, K, mesh, starts, _perturbed(t, 1.06), config)
            for config in (
                refine.RefineConfig(turned_hypotheses=1, polish_steps_deg=()),
                refine.RefineConfig(turned_hypotheses=3, polish_steps_deg=()),
                refine.RefineConfig(turned_hypotheses=3),
            )
        )
        assert three.score >= one.score and three.score >= three.start_score
        # The winner's finer turns (polish_steps_deg) keep it where they find nothing better.
        assert polished.score >= three.score


def test_each_start_may_bring_its_own_translation(scenes):
    """A tracker's previous pose is one more start with its own translation: a shared one given
    per start refines exactly as before, and a start at the true pose is found although the
    read-out's start is far off in depth and rotation."""
    cases, mesh = scenes
    image, R, t, box, _ = cases[0]
    wrong_R, wrong_t = _rotation(7), _perturbed(t, 1.4)
    shared = refine.refine_pose(image, box, K, mesh, np.stack([wrong_R, R]), wrong_t)
    per_start = refine.refine_pose(image, box, K, mesh, np.stack([wrong_R, R]), np.stack([wrong_t, wrong_t]))
    np.testing.assert_array_equal(shared.R, per_start.R)
    np.testing.assert_array_equal(shared.t, per_start.t)
    assert shared.score == per_start.score
    prior = refine.refine_pose(image, box, K, mesh, np.stack([wrong_R, R]), np.stack([wrong_t, t * 1.02]))
    # The prior's start is 2 % off in depth; renders refine to within 0.0-1.5 % (the sub-pixel reads' grain).
    assert prior.hypothesis == 1 and abs(prior.t[2] - t[2]) / t[2] < 0.016, (prior.t, t)
    assert float(metrics.rotation_error_deg(prior.R[None], R[None])[0]) < 3.0
    with pytest.raises(refine.RefineError, match=r"starting translations: expected \(3,\) or \(2, 3\)"):
        refine.refine_pose(image, box, K, mesh, np.stack([wrong_R, R]), np.stack([t, t, t]))
