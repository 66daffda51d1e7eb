"""What the command-line tests share: plain consoles and a way to run ``ssod``."""

from __future__ import annotations

from pathlib import Path

import pytest
from rich.console import Console

from tools import cli


@pytest.fixture(autouse=True)
def plain_consoles(monkeypatch):
    # Plain text whatever pytest's capture mode, so assertions never meet colour codes.
    monkeypatch.setattr(cli, "console", Console(force_terminal=False, no_color=True, width=200))
    monkeypatch.setattr(cli, "errors", Console(stderr=True, force_terminal=False, no_color=True))


@pytest.fixture
def ssod(capsys):
    """``ssod(*args)`` -> (exit code, stdout, stderr) of ``ssod ARGS``."""

    def run(*args: str | Path) -> tuple[int, str, str]:
        with pytest.raises(SystemExit) as exited:
            cli.main([str(a) for a in args])
        out, err = capsys.readouterr()
        return exited.value.code, out, err

    return run
