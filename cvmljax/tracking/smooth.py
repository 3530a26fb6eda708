"""Temporal smoothing of a track's poses (`cvml track --smooth`): the one-euro filter (Casiez et
al., CHI 2012) on SO(3) and on the translation, one filter per track."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np

from cvmljax.core.config import apply_overrides
from cvmljax.tracking import TrackError


def so3_log(R_3x3) -> np.ndarray:
    """The rotation vector (3,) rad of a rotation matrix (axis times angle, angle in [0, pi])."""
    rvec, _ = cv2.Rodrigues(np.asarray(R_3x3, np.float64))
    return rvec.reshape(3)


def so3_exp(rvec_3) -> np.ndarray:
    """The rotation matrix (3, 3) of a rotation vector (rad)."""
    R, _ = cv2.Rodrigues(np.asarray(rvec_3, np.float64).reshape(3, 1))
    return R


# ------------------------------------------------------------------------------ smoothing


@dataclass(frozen=True)
class SmoothConfig:
    """The one-euro filter of `--smooth`: cutoff = min_cutoff + beta * speed, per frame.

    A low min_cutoff removes jitter while the object is still; beta lets the cutoff rise with
    the speed so that a moving object lags little. Speeds are the filtered derivatives."""

    # Defaults set on the 120-frame synthetic sequence with the demo's predictor (GT boxes;
    # studies/track_accuracy.py): its rotation noise (~2.5 deg/frame) exceeds the true turn
    # (~1.3), so a speed-driven cutoff only let the noise through (rot_beta 0.3: jitter x0.71).
    rot_min_cutoff_hz: float = 0.7  # rotation cutoff at rest (Hz)
    rot_beta: float = 0.0  # rotation cutoff gain (Hz per rad/s of angular speed)
    t_min_cutoff_hz: float = 0.5  # translation cutoff at rest (Hz)
    t_beta: float = 0.005  # translation cutoff gain (Hz per mm/s)
    d_cutoff_hz: float = 1.0  # cutoff of the speed estimates themselves (Hz)

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise TrackError(f"SmoothConfig.{field.name}: expected a finite number >= 0, got {value!r}")
        for name in ("rot_min_cutoff_hz", "t_min_cutoff_hz", "d_cutoff_hz"):
            if getattr(self, name) <= 0:
                raise TrackError(f"SmoothConfig.{name}: expected > 0 Hz, got {getattr(self, name)}")


def smooth_with_overrides(cfg: SmoothConfig, *items: str) -> SmoothConfig:
    """cfg with smooth.FIELD=VALUE overrides (`--smooth-set`; cvmljax.core.config.apply_overrides,
    the grammar of every command); a bad item is a one-line TrackError."""
    return apply_overrides({"smooth": cfg}, items, error=TrackError)["smooth"]


def _alpha(cutoff_hz: float, dt_s: float) -> float:
    tau = 1.0 / (2.0 * math.pi * cutoff_hz)
    return 1.0 / (1.0 + tau / dt_s)


class OneEuroPose:
    """The one-euro filter of one track's poses: the translation as a 3-vector, the rotation on
    SO(3) (the step from the filtered rotation to the new one, as a rotation vector, is scaled by
    the filter's alpha: a geodesic interpolation, so the output is always a rotation)."""

    def __init__(self, cfg: SmoothConfig, fps: float):
        self.cfg, self.dt = cfg, 1.0 / float(fps)
        self.R: np.ndarray | None = None
        self.t: np.ndarray | None = None
        self.omega = np.zeros(3)  # filtered angular velocity, rad/s
        self.v = np.zeros(3)  # filtered velocity, mm/s

    def __call__(self, R_3x3, t_3) -> tuple[np.ndarray, np.ndarray]:
        R, t = np.asarray(R_3x3, np.float64), np.asarray(t_3, np.float64)
        if self.R is None:
            self.R, self.t = R.copy(), t.copy()
            return self.R.copy(), self.t.copy()
        cfg, dt = self.cfg, self.dt
        a_d = _alpha(cfg.d_cutoff_hz, dt)
        step = so3_log(self.R.T @ R)  # in the filtered rotation's frame
        self.omega = a_d * step / dt + (1.0 - a_d) * self.omega
        a_r = _alpha(cfg.rot_min_cutoff_hz + cfg.rot_beta * float(np.linalg.norm(self.omega)), dt)
        self.R = self.R @ so3_exp(a_r * step)
        self.v = a_d * (t - self.t) / dt + (1.0 - a_d) * self.v
        a_t = _alpha(cfg.t_min_cutoff_hz + cfg.t_beta * float(np.linalg.norm(self.v)), dt)
        self.t = self.t + a_t * (t - self.t)
        return self.R.copy(), self.t.copy()


class Smoother:
    """One OneEuroPose per track (none without a SmoothConfig), restarted when a track misses a
    frame or goes on from a candidate box (FrameBoxes.candidate); filters the rows of a frame in place."""

    def __init__(self, cfg: SmoothConfig | None, fps: float):
        self.cfg, self.fps = cfg, fps
        self.filters: dict[int, OneEuroPose] = {}
        self.last_seen: dict[int, int] = {}

    def __call__(self, index: int, frame_boxes, R, t) -> None:
        if self.cfg is None:
            return
        moved = frame_boxes.candidate
        for row, track_id in enumerate(frame_boxes.track_ids.tolist()):
            if not np.all(np.isfinite(t[row])):
                continue
            # A track that went on from a candidate box (found elsewhere) starts its filter afresh too.
            if self.last_seen.get(track_id) != index - 1 or (moved is not None and moved[row]):
                self.filters[track_id] = OneEuroPose(self.cfg, self.fps)
            R[row], t[row] = self.filters[track_id](R[row], t[row])
            self.last_seen[track_id] = index
