"""The tracking loop: `track(predictor, source, policy, K, OUT)` runs over a tracking.video source;
each frame's boxes (from a tracking.boxes policy) are cut into crops and estimated
(cvmljax.serve.predictor, optionally refined with the meshes), optionally smoothed, drawn (the 3D box
and axes, or the mesh) and appended to OUT/track.mp4. OUT/poses.csv (BOP19 results: scene_id,
im_id = the frame index), OUT/boxes.csv (the box of every track in every frame) and
OUT/summary.json (frames, frames/s per stage, lost frames) are rewritten atomically every
FLUSH_EVERY frames and once more when the loop ends for any reason (the end, a camera that stops,
a broken frame, Ctrl-C), where the video is closed too: what OUT holds is always complete up to
the last frame processed."""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import json
import signal
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import cv2
import numpy as np

from cvmljax.bopkit import bop_results
from cvmljax.core import atomic
from cvmljax.serve import predictor as pred
from cvmljax.tracking import TrackError, video
from cvmljax.tracking import mesh_overlay as meshes_lib
from cvmljax.tracking.boxes import FoundTrack, FrameBoxes, LostTrack
from cvmljax.tracking.smooth import SmoothConfig, Smoother

FLUSH_EVERY = 25  # frames between rewrites of poses.csv, boxes.csv and summary.json
POSES_CSV, BOXES_CSV, SUMMARY_JSON, VIDEO_MP4, STRIP_PNG = (
    "poses.csv",
    "boxes.csv",
    "summary.json",
    "track.mp4",
    "track_strip.png",
)
BOXES_HEADER = "frame,track_id,obj_id,x,y,w,h,score,pose"
STAGES = ("decode", "crop", "network", "refine", "track", "draw", "video", "write")


# ------------------------------------------------------------------------------ estimation


def estimate_frame(
    predictor: pred.Predictor, image, frame_boxes: FrameBoxes, K, readout: str, times: dict, refiner=None, priors=None
):
    """(R (N, 3, 3), t (N, 3) mm, errors {row: message}, fit scores (N,)) for a frame's boxes, estimated per
    object (pred.cut_crops + pred.estimate_from_crops: the rows `cvml predict` gives for the same
    boxes), then refined with pred.refine_poses where a refiner is given (the rows of `cvml
    predict --refine`, and with priors, (R, t) per row of the previous frame's poses, NaN where
    none, one more starting pose each); rows of an object whose estimate failed are NaN. Adds
    seconds to times["crop"], times["network"], times["refine"]. The fit scores are the
    refinement's (NaN where a row was not refined)."""
    n = len(frame_boxes.obj_ids)
    R, t, errors = np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan), {}
    scores = np.full(n, np.nan)
    for obj_id in sorted(set(frame_boxes.obj_ids.tolist())):
        rows = np.flatnonzero(frame_boxes.obj_ids == obj_id)
        start = time.perf_counter()
        crops = pred.cut_crops(image, frame_boxes.boxes[rows], predictor.objects[obj_id].image_size)
        mid = time.perf_counter()
        try:
            R[rows], t[rows] = pred.estimate_from_crops(
                predictor, crops, frame_boxes.boxes[rows], K, obj_id, readout=readout
            )
        except pred.PredictorError as err:
            errors.update({int(r): str(err) for r in rows})
        end = time.perf_counter()
        times["crop"] += mid - start
        times["network"] += end - mid
        if refiner is not None and not any(int(r) in errors for r in rows):
            prior = None if priors is None else (priors[0][rows], priors[1][rows])
            R[rows], t[rows], scores[rows] = pred.refine_poses(
                predictor, refiner, image, frame_boxes.boxes[rows], K, obj_id, R[rows], t[rows], readout, prior
            )
            times["refine"] += time.perf_counter() - end
    return R, t, errors, scores


# A candidate box is first checked by a quick search (the two read-outs' rotations, the best one
# turned, no polish: about a third of the full one's time); the candidate kept is searched in full.
CANDIDATE_SEARCH = {"codebook_hypotheses": 0, "refit_hypotheses": 2, "turned_hypotheses": 1, "polish_steps_deg": ()}


def candidate_refiner(refiner: pred.Refiner | None) -> pred.Refiner | None:
    """The refiner with CANDIDATE_SEARCH's quick search, for checking candidate boxes."""
    if refiner is None:
        return None
    return dataclasses.replace(refiner, config=dataclasses.replace(refiner.config, **CANDIDATE_SEARCH))


def estimate_apart(predictor, image, frame_boxes: FrameBoxes, K, readout, times, refiner=None, priors=None):
    """estimate_frame, with a frame's candidate boxes (FrameBoxes.candidate) estimated apart from
    the others, by the quick search of candidate_refiner: the network's outputs move in their last
    bits with its batch, and a followed track's poses must not depend on whether candidates were
    tried beside it."""
    if frame_boxes.candidate is None:
        return estimate_frame(predictor, image, frame_boxes, K, readout, times, refiner, priors)
    n = len(frame_boxes.track_ids)
    R, t, scores, errors = np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan), np.full(n, np.nan), {}
    quick = candidate_refiner(refiner)
    for group, search in (
        (np.flatnonzero(~frame_boxes.candidate), refiner),
        (np.flatnonzero(frame_boxes.candidate), quick),
    ):
        if len(group):
            prior = None if priors is None else (priors[0][group], priors[1][group])
            found = estimate_frame(predictor, image, frame_boxes.rows(group), K, readout, times, search, prior)
            R[group], t[group], scores[group] = found[0], found[1], found[3]
            errors.update({int(group[row]): message for row, message in found[2].items()})
    return R, t, errors, scores


SETTLE_PASSES = 2  # re-estimates of a track found again, each in its last pose's reprojected box


def _settle(predictor, image, frame_boxes: FrameBoxes, R, t, scores, K, readout, times, refiner, policy):
    """In place, for the rows from candidate boxes (frame_boxes.candidate): the pose searched in full
    in the candidate's box (it was checked by the quick search), then estimated anew in the box its
    reprojection gives (policy.settled_box), up to SETTLE_PASSES times, each kept only where its fit
    score is higher. The colours' window is only roughly where and how large the object is; the
    crop the network was trained on is cut around the whole object."""
    height, width = image.shape[:2]
    for row in np.flatnonzero(frame_boxes.candidate):
        track = int(frame_boxes.track_ids[row])
        pick = slice(row, row + 1)
        full = estimate_frame(predictor, image, frame_boxes.rows([row]), K, readout, times, refiner)
        if not full[2] and full[3][0] >= scores[row]:
            R[pick], t[pick], scores[pick] = full[0], full[1], full[3]
        for _ in range(SETTLE_PASSES):
            box = policy.settled_box(track, R[row], t[row], K, (height, width))
            if box is None:
                break
            one = dataclasses.replace(frame_boxes.rows([row]), boxes=box[None], candidate=None)
            R1, t1, errors, s1 = estimate_frame(predictor, image, one, K, readout, times, refiner)
            if errors or not s1[0] > scores[row]:
                break
            frame_boxes.boxes[row], R[row], t[row], scores[row] = box, R1[0], t1[0], s1[0]


def _priors(last_pose: dict, track_ids) -> tuple[np.ndarray, np.ndarray]:
    """(R (N, 3, 3), t (N, 3)) of each track's last estimated pose, NaN where it has none yet."""
    R, t = np.full((len(track_ids), 3, 3), np.nan), np.full((len(track_ids), 3), np.nan)
    for row, track in enumerate(track_ids):
        if int(track) in last_pose:
            R[row], t[row] = last_pose[int(track)]
    return R, t


def refiner_for(refiner: pred.Refiner | None, policy) -> pred.Refiner | None:
    """The refiner the loop uses with this box policy: as given where the boxes are measured
    visible boxes (detections), else with the visible-box rule off (box_margin_px < 0, box_weight
    0): a fixed or followed box says where to look, not where the object's visible part ends,
    and a followed box lags a moving object, so the outline must be free to leave it."""
    if refiner is None or policy.boxes_are_visible_boxes:
        return refiner
    config = dataclasses.replace(refiner.config, box_margin_px=-1.0, box_weight=0.0)
    return dataclasses.replace(refiner, config=config)


# ------------------------------------------------------------------------------ drawing


_TRACK_COLOUR = (255, 255, 255)
_LOST_COLOUR = (255, 80, 80)


def draw_frame(
    predictor: pred.Predictor,
    image,
    frame_boxes: FrameBoxes,
    R,
    t,
    K,
    *,
    meshes: Mapping[int, meshes_lib.DrawMesh] | None = None,
    side_by_side: bool = False,
    caption: str = "",
) -> np.ndarray:
    """The frame with each pose drawn: the mesh blended over it (meshes given) or the 3D box /
    axes (pred.draw_overlay); each box a thin white rectangle; a caption at the top left.
    side_by_side: the mesh render alone on black to the right of the frame (twice the width)."""
    out = np.ascontiguousarray(image, dtype=np.uint8).copy()
    height, width = out.shape[:2]
    render = np.zeros_like(out) if side_by_side else None
    for row, obj_id in enumerate(frame_boxes.obj_ids):
        if not np.all(np.isfinite(t[row])):
            continue
        if meshes is not None and int(obj_id) in meshes:
            drawn = meshes_lib.render(meshes[int(obj_id)], R[row], t[row], K, (height, width))
            if drawn is not None:
                rgb, mask = drawn
                out = meshes_lib.blend(out, rgb, mask)
                if render is not None:
                    render[mask] = rgb[mask]
        else:
            out = pred.draw_overlay(predictor, out, R[row : row + 1], t[row : row + 1], K, [int(obj_id)])
    for box in frame_boxes.boxes:
        x, y, w, h = (int(round(v)) for v in box)
        cv2.rectangle(out, (x, y), (x + w - 1, y + h - 1), _TRACK_COLOUR, 1)
    if caption:
        for dy, line in enumerate(caption.split("\n")):
            colour = _LOST_COLOUR if "lost" in line else _TRACK_COLOUR
            cv2.putText(out, line, (6, 18 + 18 * dy), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(out, line, (6, 18 + 18 * dy), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
    return np.concatenate([out, render], axis=1) if render is not None else out


# ------------------------------------------------------------------------------ the loop


class _Outputs:
    """What the loop has done, and its atomic rewrites of poses.csv, boxes.csv and summary.json."""

    def __init__(self, out_dir: Path, scene_id: int, header: dict, policy, video_path: Path):
        self.out_dir, self.scene_id, self.header, self.policy = out_dir, int(scene_id), header, policy
        self.video_path = video_path
        self.rows = {k: [] for k in ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")}
        self.box_lines = [BOXES_HEADER]
        self.frames = 0
        self.lost_frames = 0
        self.lost: list[LostTrack] = []
        self.found: list[FoundTrack] = []
        self.errors: list[str] = []
        self.times = dict.fromkeys(STAGES, 0.0)
        self.wall = 0.0

    def add(self, index: int, frame_boxes: FrameBoxes, R, t, seconds: float) -> None:
        ok = np.all(np.isfinite(t), axis=1)
        for row in range(len(frame_boxes.obj_ids)):
            x, y, w, h = (repr(float(v)) for v in frame_boxes.boxes[row])
            self.box_lines.append(
                f"{index},{frame_boxes.track_ids[row]},{frame_boxes.obj_ids[row]},{x},{y},{w},{h},"
                f"{float(frame_boxes.scores[row])!r},{int(ok[row])}"
            )
            if not ok[row]:
                continue
            for key, value in (
                ("scene_id", self.scene_id),
                ("im_id", index),
                ("obj_id", int(frame_boxes.obj_ids[row])),
                ("score", float(frame_boxes.scores[row])),
                ("R", R[row]),
                ("t", t[row]),
                ("time", seconds),
            ):
                self.rows[key].append(value)
        self.frames += 1

    def summary(self, stopped: str | None, video_frames: int, complete: bool) -> dict:
        frames = max(self.frames, 1)
        stages = {
            name: {
                "seconds": round(s, 4),
                "ms_per_frame": round(1000.0 * s / frames, 3),
                "frames_per_s": round(frames / s, 1) if s > 0 else None,
            }
            for name, s in self.times.items()
        }
        return {
            **self.header,
            "boxes": self.policy.record(),
            "frames": self.frames,
            "poses": len(self.rows["im_id"]),
            "seconds": round(self.wall, 3),
            "frames_per_s": round(self.frames / self.wall, 2) if self.wall > 0 else None,
            "stages": stages,
            "lost_frames": self.lost_frames,
            "lost": [dataclasses.asdict(e) for e in self.lost],
            "found_again": [dataclasses.asdict(e) for e in self.found],
            "estimate_errors": self.errors[:20],
            "stopped": stopped,
            "complete": complete,
            "outputs": {
                "poses": POSES_CSV,
                "boxes": BOXES_CSV,
                "video": str(self.video_path),
                "video_frames": video_frames,
            },
        }

    def flush(self, stopped: str | None, video_frames: int, complete: bool = False) -> dict:
        start = time.perf_counter()
        n = len(self.rows["im_id"])
        results = {
            "scene_id": np.array(self.rows["scene_id"], np.int64),
            "im_id": np.array(self.rows["im_id"], np.int64),
            "obj_id": np.array(self.rows["obj_id"], np.int64),
            "score": np.array(self.rows["score"], np.float64),
            "R": np.array(self.rows["R"], np.float64).reshape(n, 3, 3),
            "t": np.array(self.rows["t"], np.float64).reshape(n, 3),
            "time": np.array(self.rows["time"], np.float64),
        }
        bop_results.write_results_csv(self.out_dir / POSES_CSV, results)
        atomic.write_text(self.out_dir / BOXES_CSV, "\n".join(self.box_lines) + "\n")
        self.times["write"] += time.perf_counter() - start
        summary = self.summary(stopped, video_frames, complete)
        atomic.write_json(self.out_dir / SUMMARY_JSON, summary)
        return summary


def track(
    predictor: pred.Predictor,
    source: video.FrameSource,
    policy,
    K_3x3,
    out_dir,
    *,
    readout: str = "cvml",
    smooth: SmoothConfig | None = None,
    meshes: Mapping[int, meshes_lib.DrawMesh] | None = None,
    side_by_side: bool = False,
    scene_id: int = 0,
    max_frames: int | None = None,
    flush_every: int = FLUSH_EVERY,
    progress: bool = True,
    echo: Callable[[str], None] = print,
    settings: Mapping | None = None,
    video_path=None,
    refiner: pred.Refiner | None = None,
    previous_pose: bool = False,
) -> dict:
    """Poses in every frame of source; OUT/poses.csv, boxes.csv, track.mp4 and summary.json.

    policy: FixedBoxes, DetectionBoxes or FollowBoxes; K_3x3: the source's camera (px);
    smooth: a SmoothConfig to filter each track's poses (the filtered poses are written and, with
    --follow, reprojected); meshes: {obj_id: DrawMesh} to draw meshes instead of 3D boxes;
    refiner: a pred.Refiner to refine every pose with the object's mesh (refiner_for says how
    per box policy; the refined poses are written, smoothed and followed); previous_pose: the
    refinement also starts from each track's last estimated pose (a temporal prior; off by default:
    on the synthetic sequence it helps raw poses and hurts smoothed ones, docs/experiments.md);
    video_path: where the video goes (default OUT/track.mp4). Returns the summary (as
    summary.json). A frame that cannot be decoded ends the loop (summary["stopped"] says which);
    Ctrl-C (taken between frames) and frames that change size end it too and are raised again;
    in every case the outputs are written first, all complete up to the same last frame.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    K = pred.check_K(K_3x3, "camera K")
    width, height = source.size
    policy.start((height, width))
    refiner = refiner_for(refiner, policy)
    use_prior = refiner is not None and previous_pose  # the last estimates are kept only for this
    header = {
        "source": {"kind": source.kind, "name": source.name, "fps": source.fps, "width": width, "height": height},
        "frames_in_source": source.count,
        "predictor": predictor.source,
        "readout": readout,
        "K": K.tolist(),
        "scene_id": int(scene_id),
        "smooth": None if smooth is None else dataclasses.asdict(smooth),
        "mesh_overlay": meshes is not None,
        "refine": None if refiner is None else dataclasses.asdict(refiner.config),
        "refine_from_previous_pose": use_prior,
        **dict(settings or {}),
    }
    video_path = out_dir / VIDEO_MP4 if video_path is None else Path(video_path)
    outputs = _Outputs(out_dir, scene_id, header, policy, video_path)
    smoother = Smoother(smooth, source.fps)
    lost_now: dict[int, str] = {}  # track_id -> caption line, once lost
    last_pose: dict[int, tuple] = {}  # track_id -> (R, t) last estimated (before smoothing)
    recent = collections.deque(maxlen=30)  # the last frames' wall times: the bar's running fps
    total = source.count if max_frames is None else min(source.count or max_frames, max_frames)
    from tqdm import tqdm

    bar = tqdm(total=total, unit="frame", desc="track", disable=not progress, dynamic_ncols=True)
    say = bar.write if progress else echo
    stopped, complete = None, False
    frames = source.frames(max_frames)
    out_size = (2 * width if side_by_side else width, height)
    t_start = time.perf_counter()
    with video.Mp4Writer(video_path, source.fps, out_size) as writer, _deferred_interrupt() as interrupt:
        try:
            while not interrupt.is_set():
                start = time.perf_counter()
                frame = next(frames, None)
                outputs.times["decode"] += time.perf_counter() - start
                if frame is None:
                    complete, stopped = source.end_reason is None, source.end_reason
                    break
                index, image = frame.index, frame.image
                start_pose = time.perf_counter()
                boxes = policy.boxes(index, (height, width), image)
                lost_before = policy.tracks_lost()
                priors = _priors(last_pose, boxes.track_ids) if use_prior else None
                R, t, errors, scores = estimate_apart(
                    predictor, image, boxes, K, readout, outputs.times, refiner, priors
                )
                if boxes.candidate is not None:  # candidate boxes (refind): one row per track at most
                    rows = policy.accepted(boxes, scores)
                    errors = {new: errors[old] for new, old in enumerate(rows.tolist()) if old in errors}
                    boxes, R, t, scores = boxes.rows(rows), R[rows], t[rows], scores[rows]
                    _settle(predictor, image, boxes, R, t, scores, K, readout, outputs.times, refiner, policy)
                start = time.perf_counter()  # the estimates' time is booked by estimate_frame
                # The poses as estimated, before smoothing (a smoothed pose lags a moving object):
                # the prior (a refinement started from the lag settles on it; not where the box
                # policy refused the pose as a jump) and, where the policy asks, the next boxes'.
                raw_boxes = smooth is not None and policy.updates_from_raw_poses
                estimated = (R.copy(), t.copy()) if use_prior or raw_boxes else None
                smoother(index, boxes, R, t)
                pose = estimated if raw_boxes else (R, t)
                events = policy.update(index, boxes, *pose, K, (height, width), fit_scores=scores, image=image)
                if use_prior:
                    for row, track in enumerate(boxes.track_ids):
                        if int(track) not in policy.held and np.all(np.isfinite(estimated[1][row])):
                            last_pose[int(track)] = (estimated[0][row], estimated[1][row])
                outputs.times["track"] += time.perf_counter() - start
                seconds = time.perf_counter() - start_pose
                for event in events:
                    say(event.message())
                    if isinstance(event, LostTrack):
                        lost_now[event.track_id] = f"obj {event.obj_id} lost: {event.reason}"
                    else:
                        lost_now.pop(event.track_id, None)

                start = time.perf_counter()
                caption = "\n".join([f"frame {index}", *lost_now.values()])
                drawn = draw_frame(
                    predictor, image, boxes, R, t, K, meshes=meshes, side_by_side=side_by_side, caption=caption
                )
                outputs.times["draw"] += time.perf_counter() - start
                start = time.perf_counter()
                writer.write(drawn)
                outputs.times["video"] += time.perf_counter() - start
                # Booked after the frame is in the video: every output ends at the same frame.
                outputs.add(index, boxes, R, t, seconds)
                outputs.errors += [f"frame {index} obj {boxes.obj_ids[r]}: {m}" for r, m in errors.items()]
                outputs.lost += [e for e in events if isinstance(e, LostTrack)]
                outputs.found += [e for e in events if isinstance(e, FoundTrack)]
                found = sum(isinstance(e, FoundTrack) and e.was_lost for e in events)  # found again: a pose here
                outputs.lost_frames += int(bool(errors) or lost_before - found > 0)
                now = time.perf_counter()
                outputs.wall = now - t_start
                recent.append(now)
                bar.update()
                if index % 10 == 0 and len(recent) > 1:
                    fps = (len(recent) - 1) / (recent[-1] - recent[0])
                    bar.set_postfix_str(f"{fps:.1f} fps, lost frames {outputs.lost_frames}")
                if (index + 1) % flush_every == 0:
                    outputs.flush(None, writer.frames)
            if interrupt.is_set():
                raise KeyboardInterrupt
        except video.FrameError as err:
            stopped = f"stopped at a broken frame: {err}"
            say(f"track: {stopped}; the outputs hold frames 0..{outputs.frames - 1}")
        except KeyboardInterrupt:
            stopped = "interrupted (Ctrl-C)"
            raise
        except video.VideoError as err:
            stopped = str(err)
            raise
        finally:
            bar.close()
            outputs.wall = time.perf_counter() - t_start
            summary = outputs.flush(stopped, writer.frames, complete)
    return summary


@contextlib.contextmanager
def _deferred_interrupt():
    """Ctrl-C (SIGINT) sets an event that the loop reads between frames, so that poses.csv,
    boxes.csv and the video all end at the same frame; a second Ctrl-C interrupts at once.
    Off the main thread (where no handler can be set) Ctrl-C interrupts as usual."""
    event = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield event
        return
    previous = signal.getsignal(signal.SIGINT)

    def handler(signum, frame):
        event.set()
        signal.signal(signal.SIGINT, previous if callable(previous) else signal.default_int_handler)

    signal.signal(signal.SIGINT, handler)
    try:
        yield event
    finally:
        signal.signal(signal.SIGINT, previous if previous is not None else signal.default_int_handler)


def read_summary(out_dir) -> dict:
    """OUT/summary.json of a track run."""
    path = Path(out_dir) / SUMMARY_JSON
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise TrackError(f"{path}: no such file (not a cvml track output folder)") from None
