"""The one table of presets (cvmljax.core.presets): every command takes its part of the same row."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from cvmljax.core import presets

COMMANDS = {"synth": "synth", "train-ae": "ae", "train-heads": "heads", "demo": "demo"}


def _preset_choices(command: str):
    from cvmljax import cli

    parser = cli.build_parser(only=command)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return next(a for a in sub.choices[command]._actions if a.dest == "preset").choices


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_offers_the_rows_with_its_part(command):
    part = COMMANDS[command]
    assert tuple(_preset_choices(command)) == presets.names(part)
    assert all(getattr(presets.PRESETS[n], part) is not None for n in presets.names(part))


def test_a_name_means_the_same_run_in_every_command():
    """What `cvml demo --preset lmo` trains is what `cvml train-ae --preset lmo` and `cvml
    train-heads --preset lmo` build, and its synth part is the dataset the demo renders."""
    from cvmljax.commands import train_ae, train_heads

    for name in presets.names("demo"):
        row = presets.PRESETS[name]
        assert row.synth is not None and row.ae is not None and row.heads is not None
        assert row.synth.name == name  # recorded in synth_config.json
        assert row.crop_size == row.ae().model.image_size
        ae_args = argparse.Namespace(
            out="unused", resume=False, preset=name, arch=None, overrides=[], max_epochs=None, dtype=None
        )
        assert train_ae.build_config(ae_args) == row.ae()
        heads_args = argparse.Namespace(preset=name, overrides=[], symmetry_aware=False)
        assert train_heads.build_config(heads_args) == row.heads()


def test_unknown_names_and_missing_parts_are_one_line_errors():
    with pytest.raises(presets.PresetError, match=r"--preset 'huge': expected one of \['demo', 'medium'"):
        presets.preset("huge", "demo")
    with pytest.raises(presets.PresetError, match=r"'paper'.*\(the presets with a synth part\)"):
        presets.preset("paper", "synth")
    with pytest.raises(presets.PresetError, match="preset part 'model'"):
        presets.names("model")


def test_the_command_line_reads_the_table_without_jax():
    """The table is plain data in core: building every parser (`cvml --help`) imports no jax."""
    code = "import sys; from cvmljax import cli; cli.build_parser(); print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out.stderr
