"""cvml demo end to end on the tiny preset: every stage for real (pyrender, jitted training, orbax,
export), the machine-readable last line, and a re-run that reuses every finished stage."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from cvmljax import cli, demo
from cvmljax.core import presets

SUMMARY = re.compile(
    r"^demo summary: lm_cvml=(\S+) lm_codebook=(\S+) lmo_cvml=(\S+) lmo_codebook=(\S+) "
    r"lm_chance=(\S+) (?:\S+=\S+ )*minutes=(\S+)$"
)
EXTRA_KEYS = [
    f"{split}_{name}_{r}" for split in ("lm", "lmo") for name in ("rot", "mspd") for r in ("cvml", "codebook", "chance")
]


@pytest.fixture(scope="module")
def demo_runs(tmp_path_factory):
    """Two runs of `cvml demo --preset tiny` into a relative --out (orbax needs absolute paths
    internally: the relative one must still work), the second with --refine; the printed lines
    of each."""
    import os

    base = tmp_path_factory.mktemp("demo")
    old = os.getcwd()
    os.chdir(base)
    try:
        outputs = []
        for refine in (False, True):
            lines: list[str] = []
            demo.run_demo("runs/demo", preset="tiny", workers=2, refine=refine, progress=False, echo=lines.append)
            outputs.append(lines)
    finally:
        os.chdir(old)
    return base / "runs" / "demo", outputs


def test_demo_writes_reports_and_a_summary_line(demo_runs):
    out, (first, _) = demo_runs
    match = SUMMARY.match(first[-1])
    assert match, first[-1]
    values = [float(v) for v in match.groups()]
    assert all(0.0 <= v <= 1.0 for v in values[:5])
    extra = dict(item.split("=") for item in first[-1].split()[2:])
    assert all(key in extra for key in EXTRA_KEYS), sorted(extra)
    assert all(0.0 <= float(extra[k]) <= 180.0 for k in EXTRA_KEYS if "_rot_" in k)
    assert all(0.0 <= float(extra[k]) <= 1.0 for k in EXTRA_KEYS if "_mspd_" in k)
    summary = json.loads((out / "summary.json").read_text())
    assert values[0] == pytest.approx(summary["ap_adds"]["test"]["cvml"], abs=1e-4)
    for name in (
        "report.md",
        "tsne.png",
        "predict_overlay.png",
        "predictor/predictor.json",
        "eval/test/report.md",
        "eval/test_lmo/report.md",
        "obj_000001/ae/curves.png",
        "obj_000001/heads/curves.png",
        "learning_curve.png",
        "showcase.png",
    ):
        assert (out / name).is_file(), name
    report = (out / "report.md").read_text()
    assert "AP(ADD(S))" in report and "BOP19 AR_MSSD" in report and "## Learning curve" in report
    assert report.splitlines()[2] == "![inputs, reconstructions and poses](showcase.png)"
    # the tiny preset's curve: heads on 3 crops per object, then the run's own heads on all of them
    curve = summary["learning_curve"]
    assert curve["sizes"][0] == 3 and curve["sizes"][-1] > 3
    assert set(curve["splits"]) == {"test", "test_lmo"}
    assert all(0.0 <= a <= 1.0 for a in curve["splits"]["test"]["ap_adds"]["cvml"])
    # its last point is the run's own heads: the same figure as the evaluation
    assert curve["splits"]["test"]["ap_adds"]["cvml"][-1] == pytest.approx(summary["ap_adds"]["test"]["cvml"])
    assert first[-1].rsplit(" minutes=", 1)[0] in report  # (report.md is the second run's)
    # the test split's per-object rows and the paper-style table were printed
    assert any(line.lstrip().startswith("test: ADD(S)") for line in first)
    bop = summary["bop19"]["test_lmo"]["cvml"]
    assert 0.0 <= bop["bop19_average_recall_mssd"] <= 1.0


def test_demo_rerun_reuses_every_finished_stage(demo_runs):
    out, (first, second) = demo_runs
    rows = json.loads((out / "summary.json").read_text())["stages"]
    reusable = [
        r
        for r in rows
        if not r["stage"].startswith(("evaluate", "t-SNE", "predict one", "showcase", "refine", "track"))
    ]
    assert reusable and all(r["reused"] for r in reusable), [r["stage"] for r in reusable if not r["reused"]]
    # the same poses, hence the same figures, from the reused stages; --refine only adds its own
    unrefined = " ".join(item for item in second[-1].split() if "_refined=" not in item)
    assert first[-1].rsplit(" minutes=", 1)[0] == unrefined.rsplit(" minutes=", 1)[0]
    assert any("reused" in line for line in second if line.startswith("[demo] obj 1 autoencoder"))


def test_demo_ends_with_a_tracked_sequence(demo_runs):
    """The tiny preset's 4-frame sequence, tracked with the exported predictor: a pose for every
    object and frame it is visible in, the video, the strip in report.md and its line printed."""
    out, (first, second) = demo_runs
    tracked = json.loads((out / "summary.json").read_text())["track"]
    frames = presets.PRESETS["tiny"].demo.track_frames
    assert tracked["frames"] == frames and tracked["lost_frames"] == 0
    assert all(v["poses"] == v["frames"] for v in tracked["per_object"].values())
    assert (out / "track.mp4").stat().st_size > 0 and (out / "track_strip.png").is_file()
    assert (out / "track" / "poses.csv").is_file() and (out / "sequence" / "test").is_dir()
    report = (out / "report.md").read_text()
    assert "## Poses in every frame" in report and "![tracked frames](track_strip.png)" in report
    assert any(line.lstrip().startswith(f"tracked sequence ({frames} frames") for line in second)


def test_demo_refine_reports_refined_poses_beside_the_model_free_ones(demo_runs):
    out, (first, second) = demo_runs
    assert "_refined=" not in first[-1]
    extra = dict(item.split("=") for item in second[-1].split()[2:])
    for key in ("lm_cvml_refined", "lmo_cvml_refined", "lmo_mspd_cvml_refined"):
        assert 0.0 <= float(extra[key]) <= 1.0, key
    for split in ("test", "test_lmo"):
        refined = json.loads((out / "eval" / split / "refined.json").read_text())
        assert {"model-free cvml", "true-depth oracle cvml", "refined hypotheses"} <= set(refined["rows"])
        assert (out / f"refined_{split}.png").is_file()
        cells = [c for row in refined["basin"]["cells"] for c in row]
        assert sum(c["n"] for c in cells) == refined["instances"]
    assert "Refined with the object's mesh" in (out / "report.md").read_text()


def _ae_stage_after(tmp_path, before_cfg, after_cfg, before_record_edit=None):
    """Runs the demo's AE stage for after_cfg on a folder whose stage record says before_cfg;
    returns (whether the folder survived until training, the stage's lines)."""
    import types

    from cvmljax.core import atomic, stages
    from cvmljax.demo import steps

    run_dir = tmp_path / "ae"
    run_dir.mkdir(parents=True)
    (run_dir / "metrics.jsonl").write_text("{}\n")
    record = steps._ae_record(before_cfg, [])
    if before_record_edit:
        before_record_edit(record)
    atomic.write_json(run_dir / steps._AE_STAGE, {"fingerprint": stages.fingerprint(record), "inputs": record})
    kept = []

    def train_fn():
        kept.append((run_dir / "metrics.jsonl").is_file())
        return types.SimpleNamespace(stop_reason="max_epochs", epochs_completed=1, best_val_loss=1.0, best_epoch=0)

    lines: list[str] = []
    steps.train_ae_stage(steps.StageLog(echo=lines.append), "ae", run_dir, after_cfg, [], False, train_fn)
    return kept[0], lines


def test_ae_stage_keeps_runs_of_the_same_config_and_continues_longer_ones(tmp_path):
    from cvmljax.core import config

    cfg = config.with_overrides(config.demo(), "train.max_epochs=12")

    def older(record):  # a run recorded before background_prob, lr_schedule and the cadence existed
        for name in ("background_prob", "lr_schedule", "checkpoint_every_seconds"):
            del record["config"]["train"][name]

    kept, lines = _ae_stage_after(tmp_path / "a", cfg, cfg, older)
    assert kept and not any("afresh" in ln or "continuing" in ln for ln in lines)
    # Another checkpoint cadence trains the same weights: kept.
    sparse = config.with_overrides(cfg, "train.checkpoint_every_seconds=0")
    kept, lines = _ae_stage_after(tmp_path / "a2", cfg, sparse)
    assert kept and not any("afresh" in ln for ln in lines)
    # More epochs of the plateau schedule: continued, not retrained (the resume is exact).
    longer = config.with_overrides(cfg, "train.max_epochs=20")
    kept, lines = _ae_stage_after(tmp_path / "b", cfg, longer, older)
    assert kept and any("train.max_epochs 12 -> 20: continuing" in ln for ln in lines)
    # Fewer epochs, another field, or a cosine schedule (its lr depends on max_epochs): afresh.
    for name, after, before in [
        ("c", config.with_overrides(cfg, "train.max_epochs=8"), cfg),
        ("d", config.with_overrides(longer, "train.kl_weight=0.5"), cfg),
        (
            "e",
            config.with_overrides(longer, "train.lr_schedule=cosine"),
            config.with_overrides(cfg, "train.lr_schedule=cosine"),
        ),
        ("f", config.with_overrides(cfg, "train.background_prob=0.5"), cfg),
    ]:
        kept, lines = _ae_stage_after(tmp_path / name, before, after)
        assert not kept and any("training afresh" in ln for ln in lines), name


def test_ae_stage_stopped_mid_training_resumes_next_time(tmp_path):
    """A demo stopped while an autoencoder trains leaves its record, so the next one resumes the
    checkpoint instead of wiping the folder; another config still trains afresh."""
    import types

    from cvmljax.core import config
    from cvmljax.demo import steps

    cfg = config.with_overrides(config.demo(), "train.max_epochs=12")
    run_dir = tmp_path / "ae"

    def stopped():
        (run_dir / "metrics.jsonl").write_text("{}\n{}\n")  # two epochs, then the user's Ctrl-C
        raise KeyboardInterrupt

    lines: list[str] = []
    log = steps.StageLog(echo=lines.append)
    with pytest.raises(KeyboardInterrupt):
        steps.train_ae_stage(log, "ae", run_dir, cfg, [], False, stopped)
    assert (run_dir / steps._AE_STAGE).is_file()
    done = types.SimpleNamespace(stop_reason="max_epochs", epochs_completed=12, best_val_loss=1.0, best_epoch=11)
    assert steps.start_ae_stage(log, "ae", run_dir, cfg, []) == 2  # kept: the resume starts after epoch 2
    assert (run_dir / "metrics.jsonl").is_file() and not any("afresh" in ln for ln in lines)
    steps.end_ae_stage(log, "ae", run_dir, 2, done, 1.0)
    other = config.with_overrides(cfg, "train.kl_weight=0.5")
    assert steps.start_ae_stage(log, "ae", run_dir, other, []) == 0
    assert any("training afresh" in ln for ln in lines)


def test_cli_demo_rejects_unknown_preset(capsys):
    with pytest.raises(SystemExit):
        cli.main(["demo", "--preset", "huge"])
    assert "invalid choice" in capsys.readouterr().err


def test_present_targets_keeps_images_on_disk(lmo_root, tmp_path):
    path, kept, listed = demo.present_targets(
        lmo_root, "test", lmo_root / "test_targets_bop19.json", tmp_path / "t.json"
    )
    from cvmljax.bopkit import bop

    t = bop.load_test_targets(path)
    assert listed == 1445 and 0 < kept < listed
    assert int(t["inst_count"].sum()) == kept
    assert len(np.unique(t["im_id"])) <= 40  # 40 of the 200 images are on disk


def test_the_demo_and_lmo_presets_are_what_the_readme_says():
    """README "What bin/demo does" and docs/results.md's "Real LM-O images" describe the presets in
    words; each phrase below is built from the preset's own values and must be in the text."""
    root = Path(__file__).resolve().parent.parent
    readme = " ".join((root / "README.md").read_text().split())
    results = " ".join((root / "docs" / "results.md").read_text().split())
    d = presets.PRESETS["demo"]
    ae, sp = d.ae(), d.synth
    assert d.demo.synth_objects == ("figure", "mug") and d.demo.scene_recipe == "room"
    assert ae.model.arch == "base" and ae.model.width == 0.25 and d.heads().depth_readout == "size_ratio"
    for phrase in (
        f"two of the six built-in procedural objects ({d.demo.synth_objects[0]}, genus 0; "
        f"{d.demo.synth_objects[1]}, genus 1)",
        f"{sp.train_scenes * sp.images_per_scene} {d.demo.scene_recipe}-recipe training images",
        f"{sp.test_images_per_object} test crops per object",
        f"CVML-base at quarter width on {ae.model.image_size} px crops, {ae.train.max_epochs} epochs",
        "the size-ratio read-out",
        f"a {d.demo.track_frames}-frame synthetic video",
    ):
        assert phrase in readme, phrase
    assert sp.test_lmo_scenes * sp.images_per_scene == sp.test_images_per_object
    lmo = presets.PRESETS["lmo"]
    ae, sp, h = lmo.ae(), lmo.synth, lmo.heads()
    assert lmo.demo.synth_objects is None and lmo.demo.scene_recipe == "room"  # every mesh of the LM-O root
    assert (h.depth_readout, h.augmented_background_prob, h.augmented_translation) == ("size_ratio", 1.0, True)
    for phrase in (
        f"{sp.train_scenes * sp.images_per_scene:,} {lmo.demo.scene_recipe}-recipe training images with "
        f"{sp.objects_per_image[0]}-{sp.objects_per_image[1]} objects each",
        f"{ae.model.image_size} px crops, the quarter-width CVML-base, the `{ae.train.augment_preset}` augmentation, "
        f"{ae.train.max_epochs} epochs at most",
        f"the rotation MLP also on {h.augmented_copies} augmented copies over photo patches",
    ):
        assert phrase in results, phrase
    assert ae.model.width == 0.25 and ae.train.lr_schedule == "plateau"
    gpu = presets.PRESETS["lmo-gpu"]
    ae, sp = gpu.ae(), gpu.synth
    assert ae.model.width == 1.0 and ae.train.augment_preset == "real"
    phrase = (
        f"the paper's {ae.model.image_size} px full-width net, {sp.train_scenes * sp.images_per_scene:,} training "
        f"images and {ae.train.max_epochs} epochs at most"
    )
    assert phrase in readme, phrase


def test_demo_set_reaches_the_heads_and_refuses_unknown_fields(tmp_path):
    with pytest.raises(demo.DemoError, match=r"unknown field heads.depth \(known: learning_rate, "):
        demo.run_demo(tmp_path / "run", preset="tiny", overrides=("heads.depth=1",), progress=False, echo=print)
    assert not (tmp_path / "run").exists()  # refused before any work
