"""docs/cli.md, the one page of every command's flags, names every flag each command has
(and each retired one), and every command's --help points to it."""

from __future__ import annotations

import argparse
import importlib
import re
from pathlib import Path

import pytest

DOC = (Path(__file__).resolve().parents[1] / "docs" / "cli.md").read_text()
COMMANDS = ["experiments.pusht", "experiments.kitchen", "experiments.sweep",
            "experiments.report", *(f"experiments.bench.{t}" for t in (
                "lifting", "train", "eval", "policy", "official", "original_env",
                "profile_train", "profile_eval"))]


def _parser(name: str) -> argparse.ArgumentParser:
    mod = importlib.import_module(name)
    return mod.parser() if hasattr(mod, "parser") else mod.build_parser()


@pytest.mark.parametrize("name", COMMANDS)
def test_every_flag_of_every_command_is_on_the_page(name):
    p = _parser(name)
    assert "docs/cli.md" in (p.epilog or ""), f"{name}'s --help does not point to docs/cli.md"
    missing = [flag for a in p._actions for flag in a.option_strings
               if flag.startswith("--") and flag != "--help"
               and not re.search(rf"`{re.escape(flag)}[ `]", DOC)]
    assert not missing, f"{name}: flags not in docs/cli.md: {missing}"


def test_every_retired_flag_is_on_the_page():
    for name in COMMANDS:
        for a in _parser(name)._actions:
            if a.help == argparse.SUPPRESS:
                for flag in a.option_strings:
                    assert f"`{flag}`" in DOC, f"{name}: retired {flag} not in docs/cli.md"
