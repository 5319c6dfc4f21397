"""The command line's own surface: version, help text."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from scanrig import __version__
from scanrig.cli.main import app

runner = CliRunner()


def test_version_prints_the_package_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.output.strip() == f"scanrig {__version__}"


@pytest.mark.parametrize("command", ["build", "synth", "bench", "capture", "view", "puppet"])
def test_help_shows_flags_without_type_metavars(command):
    result = runner.invoke(app, [command, "--help"], env={"COLUMNS": "120"})
    assert result.exit_code == 0, result.output
    assert "--help" in result.output
    assert "<bool>" not in result.output  # a flag takes no value: "--strict  Stop at ...", not "--strict <bool>"


def test_counts_are_pluralised():
    from scanrig.cli.console import plural

    assert plural(1, "expression") == "1 expression"
    assert plural(0, "expression") == "0 expressions" and plural(3, "scan") == "3 scans"
