"""A training run's directory: config, checkpoints (orbax v1), metrics.jsonl (train.load_autoencoder reads it).

Layout of RUN_DIR:
  config.json               the AEConfig of the run (written once, atomically)
  checkpoints/latest/<step> the two newest "latest" checkpoints (every N steps, and an epoch's
                            end once train.checkpoint_every_seconds passed since the last save)
  checkpoints/best/<step>   the weights of the best validation epoch (one kept); a best epoch is
                            saved here only, so a run resumes from the newer of latest and best
                            (one orbax save, not two); one between two saves waits as a device
                            copy and is written before the next save (cvmljax.training.train)
  metrics.jsonl             one JSON line per finished epoch
  curves.png, recon/epoch_XXXX.png

Each checkpoint holds two checkpointables: "state" (the TrainState pytree: params, BatchNorm
statistics, AdamW state with the live lr, step) and "host" (JSON: epoch and batch position in
the epoch, the epoch's running loss sums, the plateau controller, best-so-far bookkeeping,
seed). orbax writes a step into a temporary directory and renames it when complete, and a new
step is complete before the older one is garbage-collected, so a kill -9 at any moment leaves
the previous checkpoint readable. The RNG needs no saving: every step's key is
fold_in(key(seed), step) and the batch order is a function of (seed, epoch).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import jax

from cvmljax.core import atomic
from cvmljax.core.config import RETIRED_FIELDS, AEConfig, ModelConfig, TrainConfig

CONFIG_NAME = "config.json"
METRICS_NAME = "metrics.jsonl"
# Fields a resumed run may change without changing the weights it ends with so far (the
# checkpoint cadence only decides how much a kill loses).
CADENCE_FIELDS = ("train.checkpoint_every_steps", "train.checkpoint_every_seconds")
RESUMABLE_CHANGES = ("train.max_epochs", *CADENCE_FIELDS)


def resumable_changes(cfg: AEConfig) -> tuple[str, ...]:
    """RESUMABLE_CHANGES for cfg's schedule: under a fixed one (cosine, constant_cosine) every
    epoch's lr depends on max_epochs, so there a changed max_epochs is another run."""
    return RESUMABLE_CHANGES if cfg.train.lr_schedule == "plateau" else CADENCE_FIELDS


class RunDirError(ValueError):
    """A run directory that cannot be used as asked (exists, or holds another config)."""


def config_to_dict(cfg: AEConfig) -> dict:
    return dataclasses.asdict(cfg)


def config_from_dict(obj: dict, where: str = "config") -> AEConfig:
    """The AEConfig of config_to_dict's output; unknown or missing sections raise RunDirError. A
    retired field (config.RETIRED_FIELDS) is dropped where it holds the value this version trains
    with, and refused in one line where it holds another."""
    try:
        sections = {name: dict(obj[name]) for name in ("model", "train")}
    except (KeyError, TypeError) as err:
        raise RunDirError(f"{where}: not an AEConfig ({err})") from None
    for name, fields in RETIRED_FIELDS.items():
        for field, kept in fields.items():
            if field in sections[name] and sections[name].pop(field) != kept:
                raise RunDirError(
                    f"{where}: {name}.{field}={obj[name][field]!r} is an option of earlier versions, retired "
                    f"(this version trains as {kept!r}); retrain with this version"
                )
    try:
        return AEConfig(model=ModelConfig(**sections["model"]), train=TrainConfig(**sections["train"]))
    except (KeyError, TypeError) as err:
        raise RunDirError(f"{where}: not an AEConfig ({err})") from None


def read_config(run_dir) -> AEConfig:
    path = Path(run_dir) / CONFIG_NAME
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no run config (is {run_dir} a cvml train-ae run directory?)")
    try:
        obj = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise RunDirError(f"{path}: not valid JSON ({err})") from None
    return config_from_dict(obj, str(path))


def looks_like_run(run_dir) -> bool:
    run_dir = Path(run_dir)
    return (run_dir / CONFIG_NAME).exists() or (run_dir / "checkpoints").exists()


def epochs_logged(run_dir) -> int:
    """Epochs a run directory's metrics.jsonl holds (its non-empty lines; 0 without the file):
    how far a run got, also while another process trains it."""
    try:
        return sum(1 for line in (Path(run_dir) / METRICS_NAME).read_text().splitlines() if line.strip())
    except OSError:
        return 0


def config_differences(a: AEConfig, b: AEConfig) -> list[str]:
    """The fields ("section.key") in which a and b differ."""
    flat_a, flat_b = config_to_dict(a), config_to_dict(b)
    return [f"{s}.{k}" for s in flat_a for k in flat_a[s] if flat_a[s][k] != flat_b[s].get(k)]


def _checkpointer(directory: Path, keep: int):
    from orbax.checkpoint import v1 as ocp

    return ocp.training.Checkpointer(
        Path(directory).absolute(),  # orbax (tensorstore's OCDBT) refuses relative paths
        preservation_policy=ocp.training.preservation_policies.LatestN(keep),
        cleanup_tmp_directories=True,  # leftovers of a save killed half-way
    )


class RunDir:
    """The files of one training run; see the module docstring for the layout."""

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir)
        self._latest = _checkpointer(self.path / "checkpoints" / "latest", keep=2)
        self._best = _checkpointer(self.path / "checkpoints" / "best", keep=1)

    @classmethod
    def open(cls, run_dir, cfg: AEConfig, *, resume: bool) -> RunDir:
        """Creates a run directory, or reopens one to resume with the same config.

        Without resume, a directory that already holds a run is refused. With resume, the
        saved config must equal cfg except in resumable_changes(cfg); a directory without a run
        yet starts fresh.
        """
        run_dir = Path(run_dir)
        config_path = run_dir / CONFIG_NAME
        if resume and config_path.is_file():
            saved = read_config(run_dir)
            diff = [d for d in config_differences(saved, cfg) if d not in resumable_changes(cfg)]
            if diff:
                raise RunDirError(
                    f"{config_path}: the run was started with a different config ({', '.join(diff)}); "
                    f"resume with the same settings or start a new run directory"
                )
        elif looks_like_run(run_dir) and not resume:
            raise RunDirError(
                f"{run_dir}: already holds a training run; pass --resume to continue it or --overwrite to replace it"
            )
        if jax.process_index() == 0:
            atomic.write_text(config_path, json.dumps(config_to_dict(cfg), indent=2) + "\n")
        return cls(run_dir)

    @property
    def curves_path(self) -> Path:
        return self.path / "curves.png"

    def grid_path(self, epoch: int) -> Path:
        return self.path / "recon" / f"epoch_{epoch + 1:04d}.png"

    def latest_step(self) -> int | None:
        latest = self._latest.latest
        return None if latest is None else int(latest.step)

    def best_step(self) -> int | None:
        best = self._best.latest
        return None if best is None else int(best.step)

    def resume_step(self) -> int | None:
        """The newest step saved anywhere (latest or best): where a resume continues."""
        steps = [s for s in (self.latest_step(), self.best_step()) if s is not None]
        return max(steps) if steps else None

    def _resume_source(self):
        latest, best = self.latest_step(), self.best_step()
        if best is not None and (latest is None or best > latest):
            return self._best, best, "best"
        return self._latest, latest, "latest"

    def last_good(self) -> str:
        _, step, name = self._resume_source()
        if step is None:
            return "none yet"
        return f"step {step} in {self.path / 'checkpoints' / name}"

    def save_latest(self, step: int, state, host: dict) -> None:
        self._latest.save_checkpointables(step, {"state": state, "host": host}, force=True)

    def save_best(self, step: int, state, host: dict) -> None:
        # A resumed run replays the steps after its latest checkpoint; the best checkpoint of a
        # replayed epoch may already exist, with identical contents (the run is deterministic).
        if self.best_step() is not None and self.best_step() >= step:
            return
        self._best.save_checkpointables(step, {"state": state, "host": host}, force=True)

    def _restore(self, which, step, abstract_state):
        restored = which.load_checkpointables(step, {"state": abstract_state, "host": None})
        return restored["state"], restored["host"]

    def restore_latest(self, abstract_state):
        """(state, host) of the newest checkpoint (latest or best, see resume_step), into the
        shapes of abstract_state."""
        which, step, _ = self._resume_source()
        return self._restore(which, step, abstract_state)

    def restore_best(self, abstract_state):
        if self.best_step() is None:
            raise FileNotFoundError(f"{self.path / 'checkpoints' / 'best'}: no best checkpoint yet")
        return self._restore(self._best, self.best_step(), abstract_state)

    def read_history(self, before_epoch: int) -> list[dict]:
        """The metrics lines of epochs < before_epoch; later lines (of epochs a resume replays)
        and a torn last line are dropped from the file too."""
        path = self.path / METRICS_NAME
        if not path.is_file():
            return []
        kept = []
        for raw in path.read_text().splitlines():
            try:
                line = json.loads(raw)
            except json.JSONDecodeError:
                continue
            if line.get("epoch", before_epoch) < before_epoch:
                kept.append(line)
        if jax.process_index() == 0:
            atomic.write_text(path, "".join(json.dumps(x) + "\n" for x in kept))
        return kept

    def append_metrics(self, line: dict) -> None:
        if jax.process_index() != 0:
            return
        with open(self.path / METRICS_NAME, "a") as f:
            f.write(json.dumps(line) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def close(self) -> None:
        self._latest.close()
        self._best.close()
