"""experiments.cli: the shared parser, demo flags, the collect command, validators."""

from __future__ import annotations

import argparse

import pytest

from experiments import cli


def test_parent_parser_flags_and_defaults():
    ap = argparse.ArgumentParser(parents=[cli.parent_parser(default_methods=("a", "b"))])
    a = ap.parse_args(["--seeds", "2", "--methods", "x,y", "--n-envs", "64", "--resume"])
    assert a.seeds == 2 and a.methods == ["x", "y"] and a.n_envs == 64 and a.resume
    b = ap.parse_args([])
    assert b.preset == "quick" and b.methods == ["a", "b"] and b.out is None and b.seeds == 3
    with pytest.raises(SystemExit, match="--seeds must be >= 1"):
        cli.check_seeds(0)


def test_collect_command_writes_once_and_refuses_to_overwrite(tmp_path, capsys):
    written = []
    path = cli.collect_command(tmp_path / "demos.npz", "unused.npz",
                               lambda p: (written.append(p), p.write_bytes(b"x")))
    assert written == [tmp_path / "demos.npz"] and path.read_bytes() == b"x"
    assert "wrote" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="exists; choose another --data"):
        cli.collect_command(path, "unused.npz", lambda p: written.append(p))
    assert len(written) == 1


def test_demo_flags_parse_with_defaults():
    p = argparse.ArgumentParser()
    cli.add_demo_flags(p, demos="expert", default_data="d.npz", n_demos_help="n",
                       eval_seed_help="e", steps_help="s")
    a = p.parse_args([])
    assert (a.command, a.data, a.n_demos, a.data_seed, a.eval_seed, a.steps, a.max_seconds) == (
        "run", None, None, 0, 0, None, None)
    a = p.parse_args(["collect", "--data", "x.npz", "--max-seconds", "5"])
    assert a.command == "collect" and str(a.data) == "x.npz" and a.max_seconds == 5.0


def test_validators_name_the_fix():
    assert cli.sampler_arg("ddpm-100") == ("ddpm", 100)
    for bad in ("ddim", "ddim-0", "euler-10"):
        with pytest.raises(argparse.ArgumentTypeError, match="ddim-10 or ddpm-100"):
            cli.sampler_arg(bad)
    assert cli.positive_int("3") == 3
    with pytest.raises(argparse.ArgumentTypeError, match=">= 1"):
        cli.positive_int("0")
