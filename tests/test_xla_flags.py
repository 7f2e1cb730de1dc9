"""The CPU flag guard: set for jaxlibs that know the flag, never for those that abort on it."""

from __future__ import annotations

import os

import pytest

from experiments import xla_flags


@pytest.mark.parametrize("version, expected", [
    ((0, 10), xla_flags.CPU_FUSION_FLAG), ((0, 6), xla_flags.CPU_FUSION_FLAG), ((0, 11), ""),
    ((1, 0), ""),
])
def test_flag_follows_jaxlib_version(monkeypatch, version, expected) -> None:
    monkeypatch.setattr(xla_flags, "_jaxlib_version", lambda: version)
    assert xla_flags.cpu_fusion_flag() == expected


def test_apply_keeps_an_explicit_setting(monkeypatch) -> None:
    monkeypatch.setattr(xla_flags, "_jaxlib_version", lambda: (0, 10))
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    xla_flags.apply_cpu_flags()
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true"
    monkeypatch.setenv("XLA_FLAGS", "--foo")
    xla_flags.apply_cpu_flags()
    assert os.environ["XLA_FLAGS"] == "--foo " + xla_flags.CPU_FUSION_FLAG
    monkeypatch.setattr(xla_flags, "_jaxlib_version", lambda: (0, 11))
    monkeypatch.setenv("XLA_FLAGS", "--foo")
    xla_flags.apply_cpu_flags()
    assert os.environ["XLA_FLAGS"] == "--foo"
