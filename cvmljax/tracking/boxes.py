"""Where each frame's boxes come from in `cvml track`: FixedBoxes (the same boxes in every frame:
the reference's no-detector mode), DetectionBoxes (a BOP detections file, image_id = frame index)
and FollowBoxes (each next box is the previous pose's reprojection, with the lost-track rule of
FollowConfig, and a lost track's candidate boxes from its colours, cvmljax.tracking.refind). A
policy gives a frame's FrameBoxes and is told the poses estimated in them."""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from cvmljax.bopkit import bop_results
from cvmljax.core import crop, geometry
from cvmljax.core.config import apply_overrides
from cvmljax.serve import predictor as pred
from cvmljax.tracking import TrackError, refind
from cvmljax.tracking import mesh_overlay as meshes_lib


@dataclass(frozen=True)
class FrameBoxes:
    """The boxes of one frame: track ids (N,), obj_ids (N,), boxes (N, 4) [x, y, w, h] px, scores (N,);
    candidate (N,) bool or None: rows that are candidate boxes for their track (several may share
    its id, beside its followed box or not; the policy's accepted() keeps at most one row per
    track once their poses are known)."""

    track_ids: np.ndarray
    obj_ids: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray
    candidate: np.ndarray | None = None

    @classmethod
    def empty(cls) -> FrameBoxes:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros(0))

    def rows(self, rows) -> FrameBoxes:
        """These rows only (an index array)."""
        rows = np.asarray(rows, np.int64)
        candidate = None if self.candidate is None else self.candidate[rows]
        return FrameBoxes(self.track_ids[rows], self.obj_ids[rows], self.boxes[rows], self.scores[rows], candidate)


@dataclass
class LostTrack:
    """A track that ended: from `frame` on it has no box, for `reason`."""

    track_id: int
    obj_id: int
    frame: int
    reason: str

    def message(self) -> str:
        return f"obj {self.obj_id} (track {self.track_id}): lost from frame {self.frame}: {self.reason}"


@dataclass
class FoundTrack:
    """A track that went on in `frame` from a candidate box (FollowConfig.refind), with the fit score
    of the pose found there: a lost track found again, or (was_lost False) one whose followed box
    fitted worse than the candidate."""

    track_id: int
    obj_id: int
    frame: int
    fit_score: float
    was_lost: bool = True

    def message(self) -> str:
        what = "found again" if self.was_lost else "moved to a better box (its own fitted poorly)"
        return (
            f"obj {self.obj_id} (track {self.track_id}): {what} in frame {self.frame} (fit score {self.fit_score:.2f})"
        )


def clip_box(box_4, width: int, height: int) -> np.ndarray | None:
    """The part [x, y, w, h] of a box inside a width x height image, None if nothing is inside."""
    x, y, w, h = (float(v) for v in box_4)
    x0, y0 = max(x, 0.0), max(y, 0.0)
    x1, y1 = min(x + w, float(width)), min(y + h, float(height))
    if x1 <= x0 or y1 <= y0:
        return None
    return np.array([x0, y0, x1 - x0, y1 - y0])


SECOND_LOOK_IOU = 0.3  # a followed track's candidates overlapping its own box more than this are not tried


def check_first_boxes(boxes_Nx4, image_hw) -> None:
    """Every given box inside the first frame (0 <= x, x + w <= W, likewise y) with w, h > 0."""
    height, width = image_hw
    for i, box in enumerate(np.asarray(boxes_Nx4, np.float64)):
        x, y, w, h = (float(v) for v in box)
        if not (np.all(np.isfinite([x, y, w, h])) and w > 0 and h > 0):
            raise TrackError(f"--box {i + 1} {[x, y, w, h]}: expected finite X,Y,W,H with W, H > 0 px")
        if x < 0 or y < 0 or x + w > width or y + h > height:
            raise TrackError(
                f"--box {i + 1} {[x, y, w, h]}: outside the {width}x{height} first frame "
                f"(expected 0 <= x, x + w <= {width}, 0 <= y, y + h <= {height})"
            )


class FixedBoxes:
    """The same boxes in every frame (the reference's no-detector mode); one track per box."""

    kind = "fixed"
    boxes_are_visible_boxes = False  # the box says where to look, not where the object ends
    updates_from_raw_poses = False  # update() is told the poses as written (smoothed or not)
    held: frozenset = frozenset()  # tracks whose pose this frame was refused (FollowBoxes)

    def __init__(self, boxes_Nx4, obj_ids_N):
        self.boxes_Nx4 = np.asarray(boxes_Nx4, np.float64).reshape(-1, 4)
        self.obj_ids = np.asarray(obj_ids_N, np.int64).reshape(-1)
        if len(self.obj_ids) != len(self.boxes_Nx4) or len(self.obj_ids) == 0:
            raise TrackError(f"{len(self.boxes_Nx4)} boxes and {len(self.obj_ids)} obj_ids: give one id per box")

    def start(self, image_hw) -> None:
        check_first_boxes(self.boxes_Nx4, image_hw)

    def boxes(self, index: int, image_hw, image=None) -> FrameBoxes:
        n = len(self.obj_ids)
        return FrameBoxes(np.arange(n), self.obj_ids, self.boxes_Nx4, np.ones(n))

    def update(self, index, frame_boxes, R, t, K, image_hw, fit_scores=None, image=None) -> list[LostTrack]:
        return []

    def tracks_lost(self) -> int:
        return 0

    def record(self) -> dict:
        return {"kind": self.kind, "boxes": self.boxes_Nx4.tolist(), "obj_ids": self.obj_ids.tolist()}


class DetectionBoxes:
    """The boxes of a BOP detections file, image_id = frame index (of one scene_id), each clipped
    to the image. Tracks (for the smoothing) join each frame's detections of an object to the
    previous frame's nearest box centre of that object."""

    kind = "detections"
    boxes_are_visible_boxes = True  # a detector's box ends where the visible part does
    updates_from_raw_poses = False
    held: frozenset = frozenset()

    def __init__(self, path, known_obj_ids, scene_id: int | None = None):
        self.path = str(path)
        dets = bop_results.load_detections(path)
        scenes = sorted(set(dets["scene_id"].tolist()))
        if scene_id is None and len(scenes) > 1:
            raise TrackError(f"{path}: detections of scenes {scenes}; pick one with --scene-id")
        keep = np.ones(len(dets["score"]), bool) if scene_id is None else dets["scene_id"] == scene_id
        if not keep.any():
            raise TrackError(f"{path}: no detections of scene_id {scene_id} (the file has {scenes})")
        unknown = sorted(set(dets["obj_id"][keep].tolist()) - {int(o) for o in known_obj_ids})
        if unknown:
            raise TrackError(
                f"{path}: obj_id {unknown[0]}: not in this predictor (it holds {sorted(int(o) for o in known_obj_ids)})"
            )
        self.dets = {k: np.asarray(v)[keep] for k, v in dets.items()}
        self._previous: dict[int, list[tuple[int, np.ndarray]]] = {}  # obj_id -> [(track_id, centre)]
        self._next_track = 0

    def start(self, image_hw) -> None:
        pass

    def boxes(self, index: int, image_hw, image=None) -> FrameBoxes:
        height, width = image_hw
        rows = np.flatnonzero(self.dets["im_id"] == index)
        kept = [(int(self.dets["obj_id"][r]), clip_box(self.dets["bbox"][r], width, height), r) for r in rows]
        kept = [(o, b, r) for o, b, r in kept if b is not None]
        track_ids, current = [], {}
        for obj_id in sorted({o for o, _, _ in kept}):
            mine = [(b, r) for o, b, r in kept if o == obj_id]
            free = list(self._previous.get(obj_id, []))
            for b, _ in mine:
                centre = b[:2] + b[2:] / 2
                if free:
                    j = int(np.argmin([np.linalg.norm(centre - c) for _, c in free]))
                    track_id = free.pop(j)[0]
                else:
                    track_id, self._next_track = self._next_track, self._next_track + 1
                track_ids.append(track_id)
                current.setdefault(obj_id, []).append((track_id, centre))
        self._previous = current
        if not kept:
            return FrameBoxes.empty()
        order = [r for obj_id in sorted({o for o, _, _ in kept}) for o, _, r in kept if o == obj_id]
        boxes = [b for obj_id in sorted({o for o, _, _ in kept}) for o, b, _ in kept if o == obj_id]
        return FrameBoxes(
            np.array(track_ids, np.int64),
            self.dets["obj_id"][order].astype(np.int64),
            np.array(boxes, np.float64),
            self.dets["score"][order].astype(np.float64),
        )

    def update(self, index, frame_boxes, R, t, K, image_hw, fit_scores=None, image=None) -> list[LostTrack]:
        return []

    def tracks_lost(self) -> int:
        return 0

    def record(self) -> dict:
        return {"kind": self.kind, "detections": self.path, "count": int(len(self.dets["score"]))}


@dataclass(frozen=True)
class FollowConfig:
    """The lost-track rule of `--follow`: the box for the next frame is refused (the track is
    lost from that frame on) when it leaves the image, becomes too small, or is implausible."""

    min_inside: float = 0.5  # least fraction of the box's area inside the image
    min_side_px: float = 8.0  # least shorter side of the box (clipped to the image), px
    max_growth: float = 1.5  # most the box's side (sqrt of its area) may grow or shrink in one frame
    max_shift: float = 0.75  # most the box's centre may move in one frame, in box sides
    max_aspect: float = 5.0  # most w / h or h / w
    calibrate: bool = True  # scale each reprojected box by the first frame's box / its reprojection
    # Frames in a row a track may keep its last box when the next one is implausible (a pose that
    # jumped: growth, shift or aspect past the limits above) before it is lost.
    hold_frames: int = 5
    # The box's side is kept within this factor of its median over the last size_window boxes
    # (about the reprojected centre): an object's apparent size changes smoothly, while a depth
    # read from the visible part of an occluded object may shrink the box frame by frame until
    # the crop no longer holds the object (docs/experiments.md, Tracking). 0: off.
    max_size_drift: float = 1.3
    size_window: int = 10
    # The drift rule per side: the width and the height each within max_size_drift of their own
    # medians (True), or the side sqrt(w h) alone (False). The shape of an object's box changes
    # smoothly too, while a pose that flipped behind an occluder reprojects to another shape at once.
    drift_per_side: bool = True
    # With --refine: a track whose fit score (cvmljax.pose.refine; 1 every outline point on an edge of
    # its orientation, 0 none near one, -inf no edge in the window) stays under min_fit_score for
    # poor_fit_frames frames in a row is lost: the image no longer holds the object where the track
    # looks (a followed box cannot find an object that moved away while hidden). 0: off.
    min_fit_score: float = 0.2
    poor_fit_frames: int = 5
    # With --refine: a lost track looks for its object again (cvmljax.tracking.refind): each frame,
    # up to refind_candidates boxes where the image's colours are most like those learned while the
    # track held (frames whose fit score reached learn_score); the track resumes at the candidate
    # whose refined pose fits best, if that fit score reaches refind_score. A followed track whose
    # last fit was under look_below gets the candidates too (a second look), beside its own box, and
    # goes on from the best one where that reaches learn_score and fits better than its own box's
    # pose (0: no second look). refind False: a lost track stays lost.
    refind: bool = True
    refind_score: float = 0.6
    learn_score: float = 0.7
    look_below: float = 0.6
    refind_candidates: int = 3
    # With --smooth: reproject the pose as estimated, before the filter (True), or the filtered one
    # (False). The filtered pose lags a moving object by design; the box only says where to look.
    box_from_raw_pose: bool = True

    def __post_init__(self):
        if not (self.max_size_drift == 0 or self.max_size_drift > 1):
            raise TrackError(
                f"FollowConfig.max_size_drift: expected 0 (off) or a factor > 1, got {self.max_size_drift}"
            )
        if self.size_window < 1:
            raise TrackError(f"FollowConfig.size_window: expected >= 1 boxes, got {self.size_window}")
        if self.poor_fit_frames < 1:
            raise TrackError(f"FollowConfig.poor_fit_frames: expected >= 1 frames, got {self.poor_fit_frames}")
        if self.refind_candidates < 1 or not (0 < self.refind_score <= 1 and 0 < self.learn_score <= 1):
            raise TrackError(
                f"FollowConfig: expected refind_candidates >= 1 and refind_score, learn_score in (0, 1], "
                f"got {self.refind_candidates}, {self.refind_score}, {self.learn_score}"
            )
        if not 0 <= self.look_below <= 1:
            raise TrackError(f"FollowConfig.look_below: expected a fit score in [0, 1], got {self.look_below}")


def follow_with_overrides(cfg: FollowConfig, *items: str) -> FollowConfig:
    """cfg with follow.FIELD=VALUE overrides (`--follow-set`; cvmljax.core.config.apply_overrides,
    the grammar of every command); a bad item is a one-line TrackError."""
    return apply_overrides({"follow": cfg}, items, error=TrackError)["follow"]


class FollowBoxes:
    """--follow: the first frame's boxes are given; each next box is the previous pose's
    reprojection: the bounding box of the object's extent points (its mesh vertices with
    --models, else its 3D model box) projected with the estimated (smoothed) pose, scaled about
    its centre by the ratio that the first frame's box had to its own reprojection (so the
    boxes keep the convention of the first one, tight or loose), then clipped to the image. A
    track whose next box breaks FollowConfig's rule is lost (reported, no more rows), except that
    an implausible box (the pose jumped) keeps the last one for up to hold_frames frames in a row:
    those tracks are `held` for the frame (the loop does not start the next refinement from their
    pose), and counted in the record. With FollowConfig.refind, a track whose colours were learned
    (cvmljax.tracking.refind; given the frames and fit scores) gets candidate boxes in each frame
    given its image while it is lost or its last fit was poor; accepted() keeps the one to go on
    from, and a lost track is found again there. Without refind (or without fit scores) a lost
    track stays lost."""

    kind = "follow"
    boxes_are_visible_boxes = False  # the box says where to look, not where the object ends

    def __init__(self, boxes_Nx4, obj_ids_N, extents: Mapping[int, np.ndarray], config: FollowConfig | None = None):
        self.first = FixedBoxes(boxes_Nx4, obj_ids_N)
        self.config = config or FollowConfig()
        missing = sorted(set(self.first.obj_ids.tolist()) - set(extents))
        if missing:
            raise TrackError(
                f"--follow: no 3D extent for obj_id {missing[0]}: the predictor has no model box for it "
                "(export it with a models_info.json) and no --models mesh was given"
            )
        self.extents = {int(o): np.asarray(p, np.float64) for o, p in extents.items()}
        self.current = self.first.boxes_Nx4.copy()
        self.active = np.ones(len(self.current), bool)
        self.scale = np.full(len(self.current), np.nan)
        self.lost: list[LostTrack] = []
        self.held: frozenset = frozenset()
        self.strikes = np.zeros(len(self.current), np.int64)  # implausible boxes in a row
        self.poor_fits = np.zeros(len(self.current), np.int64)  # frames in a row under min_fit_score
        self.last_fit = np.full(len(self.current), np.nan)  # each track's last fit score (NaN: none)
        self.held_frames: list[list[int]] = [[] for _ in range(len(self.current))]
        # The (w, h) of each track's last size_window boxes (the first frame's given one first).
        self.shapes = [collections.deque([b[2:].copy()], maxlen=self.config.size_window) for b in self.current]
        self.clamped_frames: list[list[int]] = [[] for _ in range(len(self.current))]
        self.colours: list[refind.ColourModel | None] = [None] * len(self.current)
        self.searched_frames = np.zeros(len(self.current), np.int64)  # frames with candidates, per track
        self.found: list[FoundTrack] = []

    @property
    def updates_from_raw_poses(self) -> bool:
        """Whether update() is told the poses before smoothing (FollowConfig.box_from_raw_pose)."""
        return self.config.box_from_raw_pose

    def start(self, image_hw) -> None:
        self.first.start(image_hw)

    def boxes(self, index: int, image_hw, image=None) -> FrameBoxes:
        rows = np.flatnonzero(self.active)
        track_ids, boxes, candidate = [rows.astype(np.int64)], [self.current[rows]], [np.zeros(len(rows), bool)]
        cfg = self.config
        if image is not None and cfg.refind:
            # Lost tracks, and followed ones whose last fit was doubtful (a second look before they are lost).
            doubtful = ~self.active | (self.last_fit < cfg.look_below)
            for track in np.flatnonzero(doubtful):
                if self.colours[track] is None:
                    continue
                found = refind.proposals(self.colours[track], image, cfg.refind_candidates, cfg.min_side_px)
                if self.active[track]:
                    # A second look is for the object elsewhere (where the track's own box is, it looks
                    # already), and only at the likeliest place: it costs a refinement per candidate.
                    found = found[crop.box_iou(self.current[track], found) < SECOND_LOOK_IOU][:1]
                if len(found):
                    track_ids.append(np.full(len(found), track, np.int64))
                    boxes.append(found)
                    candidate.append(np.ones(len(found), bool))
                    self.searched_frames[track] += 1
        track_ids, boxes, candidate = np.concatenate(track_ids), np.concatenate(boxes), np.concatenate(candidate)
        candidate = candidate if candidate.any() else None
        return FrameBoxes(
            track_ids, self.first.obj_ids[track_ids], boxes.reshape(-1, 4), np.ones(len(track_ids)), candidate
        )

    def accepted(self, frame_boxes: FrameBoxes, fit_scores) -> np.ndarray:
        """The rows (indices) to keep once the poses in frame_boxes are known, one per track at most:
        a track's followed box, unless one of its candidates fits better and reaches learn_score
        (then the best candidate); a lost track's best candidate if it reaches refind_score, else
        none (NaN scores never do)."""
        if frame_boxes.candidate is None:
            return np.arange(len(frame_boxes.track_ids))
        scores = np.full(len(frame_boxes.boxes), np.nan) if fit_scores is None else np.asarray(fit_scores, np.float64)
        scores = np.nan_to_num(scores, nan=-np.inf)
        keep = []
        for track in np.unique(frame_boxes.track_ids):
            rows = np.flatnonzero(frame_boxes.track_ids == track)
            own = rows[~frame_boxes.candidate[rows]]
            found = rows[frame_boxes.candidate[rows]]
            best = found[np.argmax(scores[found])] if len(found) else None
            # Taking over from the track's own box needs the fit of a frame that teaches colours.
            floor = max(self.config.refind_score, self.config.learn_score) if len(own) else self.config.refind_score
            if best is not None and scores[best] >= floor and all(scores[best] > scores[own]):
                keep.append(int(best))
            else:
                keep += own.tolist()
        return np.array(sorted(keep), np.int64)

    def reprojection(self, obj_id: int, R, t, K) -> np.ndarray:
        """The box [x, y, w, h] px around the object's extent points under the pose (unscaled)."""
        uv = geometry.project_points(self.extents[int(obj_id)], R, t, K)
        return crop.bbox_from_points(uv)

    def _reprojected(self, track: int, R, t, K) -> tuple[np.ndarray | None, str]:
        """(the track's object's reprojection under the pose, unscaled, or None, why not)."""
        try:
            raw = self.reprojection(self.first.obj_ids[track], R, t, K)
        except geometry.GeometryError:
            return None, "the estimated pose puts part of the object behind the camera"
        if not (np.all(np.isfinite(raw)) and raw[2] > 0 and raw[3] > 0):
            return None, "the reprojected box is degenerate"
        return raw, ""

    def settled_box(self, track: int, R, t, K, image_hw) -> np.ndarray | None:
        """For a candidate's pose (a track found again): the box its reprojection gives, scaled as
        the track's boxes are, inside the image (None where there is none): the box the track would
        follow with, a better crop than the colours' window."""
        raw, _ = self._reprojected(track, R, t, K)
        if raw is None or np.isnan(self.scale[track]):
            return None
        size = self.scale[track] * raw[2:]
        box = clip_box(np.concatenate([raw[:2] + raw[2:] / 2 - size / 2, size]), image_hw[1], image_hw[0])
        return None if box is None or min(box[2], box[3]) < self.config.min_side_px else box

    def _next_box(self, track: int, R, t, K, image_hw) -> tuple[np.ndarray | None, str, bool, bool]:
        """(the next box or None, why not, whether it was refused as implausible, whether
        max_size_drift resized it)."""
        cfg, height, width = self.config, image_hw[0], image_hw[1]
        raw, reason = self._reprojected(track, R, t, K)
        if raw is None:
            return None, reason, False, False
        if np.isnan(self.scale[track]):
            given = self.first.boxes_Nx4[track]
            ratio = math.sqrt(given[2] * given[3] / (raw[2] * raw[3])) if cfg.calibrate else 1.0
            self.scale[track] = float(np.clip(ratio, 0.5, 2.0))
        k, clamped = self.scale[track], False
        size = k * raw[2:]
        if cfg.max_size_drift > 0:
            shapes, drift = np.stack(self.shapes[track]), cfg.max_size_drift
            if cfg.drift_per_side:
                median = np.median(shapes, axis=0)
                kept = np.minimum(np.maximum(size, median / drift), median * drift)
                size, clamped = kept, bool(np.any(kept != size))
            else:
                side = k * math.sqrt(raw[2] * raw[3])
                median = float(np.median(np.sqrt(shapes[:, 0] * shapes[:, 1])))
                kept = min(max(side, median / drift), median * drift)
                k, clamped = k * kept / side, kept != side
                size = k * raw[2:]
        centre = raw[:2] + raw[2:] / 2
        box = np.concatenate([centre - size / 2, size])
        inside = clip_box(box, width, height)
        area = box[2] * box[3]
        if inside is None or inside[2] * inside[3] < cfg.min_inside * area:
            return None, f"the box left the image (less than {cfg.min_inside:.0%} of it inside)", False, clamped
        if min(inside[2], inside[3]) < cfg.min_side_px:
            return None, f"the box became too small (a side under {cfg.min_side_px:g} px)", False, clamped
        prev = self.current[track]
        growth = math.sqrt(area / (prev[2] * prev[3]))
        if not 1.0 / cfg.max_growth <= growth <= cfg.max_growth:
            return None, f"implausible: the box changed size x{growth:.2f} in one frame", True, clamped
        shift = float(np.linalg.norm(centre - (prev[:2] + prev[2:] / 2))) / max(prev[2], prev[3])
        if shift > cfg.max_shift:
            return None, f"implausible: the box moved {shift:.2f} of its side in one frame", True, clamped
        aspect = max(box[2] / box[3], box[3] / box[2])
        if aspect > cfg.max_aspect:
            return None, f"implausible: aspect {aspect:.1f} (at most {cfg.max_aspect:g})", True, clamped
        return inside, "", False, clamped

    def update(
        self, index: int, frame_boxes: FrameBoxes, R, t, K, image_hw, fit_scores=None, image=None
    ) -> list[LostTrack | FoundTrack]:
        """Next boxes from this frame's poses (R, t rows of frame_boxes; NaN where there is none);
        fit_scores: the refinement's fit score per row (NaN or None where the pose was not refined);
        image: the frame (RGB), where the lost tracks' colours are to be learned (refind). A row of
        a candidate box (accepted) goes on from there: a FoundTrack event, then followed on."""
        events, held = [], set()
        cfg = self.config
        for row, track in enumerate(frame_boxes.track_ids):
            score = np.nan if fit_scores is None else float(fit_scores[row])
            if frame_boxes.candidate is not None and frame_boxes.candidate[row]:
                was_lost = not self.active[track]
                self._resume(int(track), frame_boxes.boxes[row])
                events.append(FoundTrack(int(track), int(self.first.obj_ids[track]), int(index), score, was_lost))
            if image is not None and cfg.refind and score >= cfg.learn_score:
                mask = refind.outline_mask(self.extents[int(self.first.obj_ids[track])], R[row], t[row], K, image_hw)
                if mask is not None:
                    self.colours[track] = refind.learn(self.colours[track], image, mask, frame_boxes.boxes[row])
            if cfg.min_fit_score > 0 and not np.isnan(score):
                self.poor_fits[track] = self.poor_fits[track] + 1 if score < cfg.min_fit_score else 0
            self.last_fit[track] = score
            if not np.all(np.isfinite(t[row])):
                box, reason, implausible, clamped = None, "no pose in this frame", False, False
            elif cfg.min_fit_score > 0 and self.poor_fits[track] >= cfg.poor_fit_frames:
                box, implausible, clamped = None, False, False
                reason = (
                    f"the image no longer supports the pose (fit score under {cfg.min_fit_score:g} "
                    f"for {cfg.poor_fit_frames} frames)"
                )
            else:
                box, reason, implausible, clamped = self._next_box(int(track), R[row], t[row], K, image_hw)
            if box is None and implausible and self.strikes[track] < self.config.hold_frames:
                self.strikes[track] += 1
                self.held_frames[track].append(int(index))
                held.add(int(track))  # the last box stands for the next frame
            elif box is None:
                self.active[track] = False
                events.append(LostTrack(int(track), int(self.first.obj_ids[track]), index + 1, reason))
            else:
                self.current[track], self.strikes[track] = box, 0
                self.shapes[track].append(box[2:].copy())
                if clamped:
                    self.clamped_frames[track].append(int(index))
        self.lost += [e for e in events if isinstance(e, LostTrack)]
        self.found += [e for e in events if isinstance(e, FoundTrack)]
        self.held = frozenset(held)
        return events

    def _resume(self, track: int, box) -> None:
        """A track starts again from a candidate box: its histories start afresh there."""
        self.active[track] = True
        self.current[track] = np.asarray(box, np.float64).copy()
        self.strikes[track], self.poor_fits[track] = 0, 0
        self.shapes[track] = collections.deque([self.current[track][2:].copy()], maxlen=self.config.size_window)

    def tracks_lost(self) -> int:
        """How many of the given tracks are lost (they have no box in the frames after)."""
        return int((~self.active).sum())

    def record(self) -> dict:
        return {
            **self.first.record(),
            "kind": self.kind,
            "rule": dataclasses.asdict(self.config),
            "scale": [None if np.isnan(s) else float(s) for s in self.scale],
            "held_frames": self.held_frames,  # per track: frames whose implausible box was not taken
            "size_clamped_frames": self.clamped_frames,  # per track: frames whose box size max_size_drift kept
            "searched_frames": self.searched_frames.tolist(),  # per track: frames with candidate boxes (refind)
        }


def model_extents(predictor: pred.Predictor, meshes: Mapping[int, meshes_lib.DrawMesh] | None = None) -> dict:
    """{obj_id: extent points (P, 3) mm} for FollowBoxes: the mesh's vertices where a mesh is
    given, else the 8 corners of the predictor's model box (models_info)."""
    out = {}
    for obj_id, obj in predictor.objects.items():
        if meshes and obj_id in meshes:
            out[obj_id] = meshes[obj_id].vertices
        elif obj.model_box is not None:
            out[obj_id] = geometry.box_corners(obj.model_box.min_xyz, obj.model_box.size_xyz)
    return out
