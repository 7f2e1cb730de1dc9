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
    with pytest.raises(cli.UsageError, match="exists; choose another --data"):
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
    with pytest.raises(argparse.ArgumentTypeError, match="an integer >= 1, got '1.5'"):
        cli.positive_int("1.5")
    assert cli.nonneg_int("0") == 0 and cli.nonneg_float("0") == 0.0
    assert cli.positive_float("2.5") == 2.5
    for fn, bad in ((cli.nonneg_int, "-1"), (cli.positive_float, "0"),
                    (cli.positive_float, "inf"), (cli.positive_float, "nan"),
                    (cli.nonneg_float, "-0.1")):
        with pytest.raises(argparse.ArgumentTypeError, match="must be"):
            fn(bad)
    assert cli.csv_list(["a", "b"])("b, a") == ["b", "a"]
    with pytest.raises(argparse.ArgumentTypeError, match="unknown 'c'; choose from a, b"):
        cli.csv_list(["a", "b"])("a,c")


def test_parse_errors_are_one_line_and_retired_flags_say_what_replaced_them(capsys):
    p = cli.ArgumentParser(prog="tool", parents=[cli.parent_parser(methods=["a", "b"])])
    cli.retired_flags(p, {"--quick": "now --preset quick"})
    for argv, words in ((["--n-envs", "0"], "argument --n-envs: must be >= 1, got 0"),
                        (["--methods", "a,z"], "argument --methods: unknown 'z'"),
                        (["--quick"], "--quick is retired: now --preset quick (CHANGELOG.md)"),
                        (["--nope"], "unrecognized arguments: --nope")):
        with pytest.raises(SystemExit) as e:
            p.parse_args(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and err.count("\n") == 1 and err.startswith("tool: error: ")
        assert words in err, err
    assert "--quick" not in p.format_help()  # retired flags are hidden


def test_user_errors_are_one_line_and_bugs_keep_their_traceback(capsys, tmp_path):
    def bad_file():
        with cli.user_errors(f"--data {tmp_path}", "pass a .npz"):
            raise ValueError("cannot read\n  the file")

    with pytest.raises(SystemExit) as e:
        cli.user_errors_exit("tool", bad_file)
    assert e.value.code == 2
    want = f"tool: error: --data {tmp_path}: cannot read the file; pass a .npz\n"
    assert capsys.readouterr().err == want
    with pytest.raises(SystemExit) as e:
        cli.user_errors_exit("tool", lambda: (_ for _ in ()).throw(SystemExit("--x is bad")))
    assert e.value.code == 2 and capsys.readouterr().err == "tool: error: --x is bad\n"
    with pytest.raises(KeyError):  # not a user error: the traceback stays
        cli.user_errors_exit("tool", lambda: {}["missing"])
    with pytest.raises(SystemExit) as e:  # an exit status passes through
        cli.user_errors_exit("tool", lambda: (_ for _ in ()).throw(SystemExit(0)))
    assert e.value.code == 0
    assert cli.user_errors_exit("tool", lambda: 7) == 7


def test_sampling_flags_set_only_what_is_given():
    p = argparse.ArgumentParser()
    cli.add_sampling_flags(p)
    assert cli.sampling_changes(p.parse_args([])) == {}
    a = p.parse_args(["--sampler", "ddpm-50", "--no-truncate", "--condition-cache",
                      "--attn-impl", "reduce"])
    assert cli.sampling_changes(a) == {"sampler": "ddpm", "denoising_steps": 50,
                                       "truncate": False, "condition_cache": True,
                                       "attn_impl": "reduce"}
    assert cli.given_sampling_flags(a) == ("--sampler ddpm-50 --no-truncate --condition-cache "
                                           "--attn-impl reduce")
    opts = cli.sampling_options(a)
    assert (opts.sampler, opts.denoising_steps, opts.dtype) == ("ddpm", 50, "float32")
    with pytest.raises(cli.UsageError, match="^--sampler ddpm-50 --ddim-eta 0.3: ddim_eta=0.3"):
        cli.sampling_options(p.parse_args(["--sampler", "ddpm-50", "--ddim-eta", "0.3"]))
