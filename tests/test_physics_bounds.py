"""The bounds tool (envs.physics_bounds): action kinds, statistics, CLI. The bounds themselves
are tested in tests/test_pusht_env.py and tests/test_kitchen_env.py."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import kitchen as K
from envs import physics_bounds as PB


def test_action_kinds():
    key = jax.random.PRNGKey(0)
    a = np.asarray(PB.make_actions("pusht", "random", key=key, n_envs=3, n_steps=40))
    assert a.shape == (3, 40, 2) and a.min() >= 0 and a.max() <= 512 and a.std() > 100
    k = np.asarray(PB.make_actions("kitchen", "random", key=key, n_envs=3, n_steps=40))
    assert k.shape == (3, 40, 3) and np.abs(k).max() <= 1 and k.std() > 0.4
    e = np.asarray(PB.make_actions("kitchen", "extreme", key=key, n_envs=3, n_steps=40))
    assert set(np.unique(e)) == {-PB.EXTREME, PB.EXTREME}
    assert (np.diff(e, axis=1) != 0).any(axis=2).mean() > 0.6  # a new corner most steps
    h = np.asarray(PB.make_actions("pusht", "extreme_hold", key=key, n_envs=3, n_steps=25))
    assert h.shape == (3, 25, 2) and set(np.unique(h)) == {-PB.EXTREME, PB.EXTREME}
    changes = np.nonzero((np.diff(h, axis=1) != 0).any(axis=(0, 2)))[0] + 1
    assert set(changes) <= {PB.HOLD_STEPS, 2 * PB.HOLD_STEPS} and len(changes) > 0
    np.testing.assert_array_equal(
        a, PB.make_actions("pusht", "random", key=key, n_envs=3, n_steps=40))  # same key
    with pytest.raises(ValueError, match="kind"):
        PB.make_actions("pusht", "wild", key=key, n_envs=1, n_steps=1)
    with pytest.raises(ValueError, match="env"):
        PB.make_actions("cartpole", "random", key=key, n_envs=1, n_steps=1)
    with pytest.raises(ValueError, match="n_envs"):
        PB.make_actions("pusht", "random", key=key, n_envs=0, n_steps=1)


def test_excess_and_statistics_by_hand():
    ee = jnp.array([[0.0, 0.0, 0.5], [0.7, 0.0, 0.5], [0.0, -0.36, 0.01]])
    np.testing.assert_allclose(PB.workspace_excess(ee), [0.0, 0.05, 0.04], atol=1e-6)
    lo, hi = np.array([-1.0, 0.0]), np.array([0.0, 0.3])
    q = jnp.array([[-1.2, 0.1], [0.05, 0.35]])
    np.testing.assert_allclose(PB.range_excess(q, lo, hi), [[0.2, 0.0], [0.05, 0.05]], atol=1e-6)
    depth = np.zeros((4, 5))
    depth[0, 2], depth[1, -1], depth[2, -1] = 10.0, 3.0, 1.0
    s = PB.pusht_summary(depth)
    assert s["max_px"] == 10.0 and s["final_over_2px"] == 1
    assert s["steps_over_2px"] == pytest.approx(2 / 20) and s["median_env_max_px"] == 2.0
    joints = np.zeros((2, 3, K.N_OBJ))
    joints[1, 2, 4] = 0.02
    ks = PB.kitchen_summary({"ee": np.full((2, 3), 1e-3), "joints": joints,
                             "contact": np.array([[0.0, 0.01, 0.0], [0.02, 0.0, 0.0]])})
    assert ks["ee_max_mm"] == pytest.approx(1.0) and ks["contact_max_mm"] == pytest.approx(20.0)
    assert ks["hinge_max"] == pytest.approx(0.02) and ks["envs_joint_over_0.01"] == 1
    with pytest.raises(ValueError, match="starts"):
        PB.pusht_wall_penetration(np.zeros((2, 4)), np.zeros((2, 3, 2)))
    with pytest.raises(ValueError, match="actions"):
        PB.pusht_wall_penetration(np.zeros((2, 5)), np.zeros((3, 3, 2)))


def test_cli_help_and_flag_errors(capsys):
    with pytest.raises(SystemExit):
        PB.main(["--help"])
    text = capsys.readouterr().out
    for flag in ("--n-envs", "--steps", "--seed", "--kinds", "--original", "pusht", "kitchen"):
        assert flag in text
    for argv in (["kitchen", "--original"], ["pusht", "--n-envs", "0"], ["pusht", "--kinds", "x"]):
        with pytest.raises(SystemExit) as e:
            PB.main(argv)
        assert e.value.code == 2, argv


def test_cli_tables_every_kind_and_the_original(monkeypatch, capsys):
    # The rollouts are replaced by records made from their arguments (the real ones compile
    # the env for a minute on a 2-core CPU; tests/test_pusht_env.py and test_kitchen_env.py
    # measure the bounds themselves): this checks the wiring, starts, shapes and the table.
    seen = []

    def fake_pusht(starts, actions, **_):
        assert starts.shape == (2, 5) and actions.shape == (2, 3, 2)
        seen.append(("mjx", actions))
        return np.full((2, 3), 1.0)

    def fake_original(starts, actions):
        seen.append(("original", actions))
        return np.full((2, 3), 4.0)

    def fake_kitchen(keys, actions, **_):
        assert len(keys) == 2 and actions.shape == (2, 3, 3)
        return {"ee": np.zeros((2, 3)), "joints": np.zeros((2, 3, K.N_OBJ)),
                "contact": np.full((2, 3), 0.03)}

    monkeypatch.setattr(PB, "pusht_wall_penetration", fake_pusht)
    monkeypatch.setattr(PB, "original_pusht_wall_penetration", fake_original)
    monkeypatch.setattr(PB, "kitchen_excess", fake_kitchen)
    rows = PB.main(["pusht", "--n-envs", "2", "--steps", "3", "--original"])
    assert list(rows) == [f"{w}, {k}" for k in PB.ACTION_KINDS for w in ("MJX", "original")]
    assert rows["original, extreme"]["final_over_2px"] == 2
    assert rows["MJX, random"]["max_px"] == 1.0
    assert [w for w, _ in seen] == ["mjx", "original"] * len(PB.ACTION_KINDS)
    for i in range(0, len(seen), 2):  # the original gets the same actions
        np.testing.assert_array_equal(seen[i][1], seen[i + 1][1])
    assert seen[0][1].max() <= 512 and np.abs(seen[2][1]).min() == PB.EXTREME
    out = capsys.readouterr().out
    assert "pusht: 2 envs x 3 steps, seed 0" in out and "| original, extreme_hold |" in out
    rows = PB.main(["kitchen", "--n-envs", "2", "--steps", "3", "--kinds", "random"])
    assert list(rows) == ["MJX, random"] and rows["MJX, random"]["contact_max_mm"] == 30.0
