"""wpjax.train.drive on a Job that is not fit's: a numpy program of two members (no compile),
a fingerprint with a part of its own, exact resume from its checkpoints, and its checks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from wpjax import errors, train
from wpjax.fingerprint import Fingerprint

PARTS = {"policy": {"name": "geometric"}, "train": {"rate": 0.9}, "dataset": {"sha256": "-"},
         "seeds": [3, 4]}


def geometric(calls, *, with_abstract=True, loss_shape=None):
    """Members w <- 0.9 w + 1 per step from w0 = (3, 4); loss = sum(w) per member and step."""
    def init():
        calls.append("init")
        return {"w": np.array([[3.0, 3.0], [4.0, 4.0]], np.float32)}

    def step(w, n):
        losses = []
        for _ in range(n):
            w = np.float32(0.9) * w + np.float32(1.0)
            losses.append(w.sum(axis=1))
        return w, np.stack(losses, axis=1)

    def train_fn(states, n):
        w, losses = step(np.asarray(states["w"]), n)
        loss = losses if loss_shape is None else np.zeros(loss_shape)
        return {"w": w}, {"loss": loss, "rate": np.full_like(losses, 0.9)}

    def abstract():
        calls.append("abstract")
        return {"w": np.zeros((2, 2), np.float32)}

    return train.Program(init=init, train=train_fn, eval_params=lambda s: s,
                         abstract=abstract if with_abstract else None)


def job(program, parts=PARTS, **kw):
    kw = {"steps": 8, "log_every": 2, "ckpt_every": 4, "keep_last": 2, "keep_best": 0,
          "best_key": None, **kw}
    return train.Job(name="geometric", fingerprint=Fingerprint.create(parts), members=(3, 4),
                     start=lambda: program, **kw)


def test_a_job_resumes_exactly_on_its_own_fingerprint(tmp_path):
    parts = {**PARTS, "sweep": {"grid": [1, 2]}}
    calls = []
    straight = train.drive(job(geometric(calls), parts), tmp_path / "a", progress=False)
    assert straight.finished and straight.step == 8 and calls == ["init"]
    assert [r["step"] for r in straight.metrics] == [2, 4, 6, 8]
    assert np.shape(straight.metrics[0]["loss_per_seed"]) == (2,)
    calls.clear()
    part = train.drive(job(geometric(calls), parts), tmp_path / "b", progress=False, stop_at=4)
    assert not part.finished and part.step == 4
    resumed = train.drive(job(geometric(calls), parts), tmp_path / "b", progress=False)
    assert calls == ["init", "abstract"]  # restored into the abstract template: no init
    np.testing.assert_array_equal(np.asarray(resumed.states["w"]), straight.states["w"])
    strip = [{k: v for k, v in r.items() if k != "time"} for r in resumed.metrics]
    assert strip == [{k: v for k, v in r.items() if k != "time"} for r in straight.metrics]
    doc = json.loads((tmp_path / "b" / "config.json").read_text())
    assert doc["sweep"] == {"grid": [1, 2]}
    # the job's own part is compared like the others, and load reads fit runs only
    other = {**PARTS, "sweep": {"grid": [1, 3]}}
    with pytest.raises(errors.FingerprintMismatch, match=r"sweep.grid: \[1, 2\] in the check"):
        train.drive(job(geometric(calls), other), tmp_path / "b", progress=False)
    with pytest.raises(errors.RunDirError, match="not a run of wpjax.train.fit"):
        train.load(tmp_path / "b")
    # without an abstract template, init() is the template (fit's way)
    calls.clear()
    done = train.drive(job(geometric(calls, with_abstract=False), parts), tmp_path / "b",
                       progress=False)
    assert calls == ["init"] and done.finished and done.first_chunk_seconds is None


def test_a_job_and_its_program_are_checked(tmp_path):
    with pytest.raises(ValueError, match="Job.steps must be >= 1"):
        job(geometric([]), steps=0)
    with pytest.raises(ValueError, match="Job.members"):
        train.Job(name="x", fingerprint=Fingerprint.create(PARTS), members=(),
                  start=lambda: geometric([]), steps=1, log_every=1, ckpt_every=1)
    no_seeds = {k: v for k, v in PARTS.items() if k != "seeds"}
    with pytest.raises(ValueError, match=r"lacks the parts \['seeds'\]"):
        train.drive(job(geometric([]), no_seeds), tmp_path / "a", progress=False)
    with pytest.raises(ValueError, match="best_key names the selection value"):
        train.drive(job(geometric([]), best_key="val_loss"), None, progress=False)
    with pytest.raises(ValueError, match=r"'loss' of shape \(n_members=2, n_steps=2\), got "
                                         r"'loss' of shape \(2,\)"):
        train.drive(job(geometric([], loss_shape=(2,))), None, progress=False)
