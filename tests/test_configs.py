"""wpjax.configs (JSON round trips of every config class) and wpjax.fingerprint."""

import dataclasses
import importlib
import inspect
import json
import pkgutil

import numpy as np
import pytest

import wpjax.algos
import wpjax.nn
from wpjax import configs, data, errors, fingerprint, train
from wpjax.nn import WaveletConfig


def _config_classes(package):
    out = {}
    for info in pkgutil.iter_modules(package.__path__, package.__name__ + "."):
        mod = importlib.import_module(info.name)
        for name, obj in vars(mod).items():
            if (inspect.isclass(obj) and dataclasses.is_dataclass(obj)
                    and obj.__module__ == mod.__name__ and name.endswith("Config")):
                out[name] = obj
    return out


ALGO_CLASSES = _config_classes(wpjax.algos)
NN_CLASSES = _config_classes(wpjax.nn)


def _presets():
    """Every preset of every policy and trunk config class, plus edge values."""
    cases = {}
    for info in pkgutil.iter_modules(wpjax.algos.__path__, "wpjax.algos."):
        mod = importlib.import_module(info.name)
        for name, fn in vars(mod).items():
            if (inspect.isfunction(fn) and fn.__module__ == mod.__name__
                    and not inspect.signature(fn).parameters
                    and type(getattr(fn, "__annotations__", {}).get("return")) is str
                    and fn.__annotations__["return"].endswith("Config")):
                cases[f"{info.name}.{name}"] = fn()
    for name, cls in NN_CLASSES.items():
        cases[f"{name}()"] = cls()
        for preset in ("quick", "kitchen", "carla", "pusht"):
            if hasattr(cls, preset):
                cases[f"{name}.{preset}"] = getattr(cls, preset)()
    for name, cls in ALGO_CLASSES.items():
        cases[f"{name}()"] = cls()
    wave = WaveletConfig.quick(dilation_schedule=(1, 2), lifting_depth=None)
    cases["WaveletConfig tuple schedule"] = wave
    cases["BeTConfig wavelet trunk"] = dataclasses.replace(
        importlib.import_module("wpjax.algos.bet").quick(), trunk=wave, pad_before=3)
    for name in ("quick", "bet_kitchen", "dp_pusht", "ibc"):
        cases[f"TrainConfig.{name}"] = getattr(train.TrainConfig, name)()
    cases["TrainConfig no clip"] = train.TrainConfig(grad_clip=None, ema=False, lr=1)
    return cases


PRESETS = _presets()


def test_every_policy_and_trunk_config_class_is_covered():
    assert set(ALGO_CLASSES) == {"BeTConfig", "VQBeTConfig", "DiffusionConfig", "IBCConfig"}
    assert set(NN_CLASSES) == {"MinGPTConfig", "WaveletConfig", "TDiffConfig",
                               "DPWaveletConfig"}
    covered = {type(c).__name__ for c in PRESETS.values()}
    covered |= {type(c.trunk).__name__ for c in PRESETS.values() if hasattr(c, "trunk")}
    assert set(ALGO_CLASSES) | set(NN_CLASSES) <= covered
    assert len([k for k in PRESETS if k.startswith("wpjax.algos.")]) >= 12


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_config_json_round_trip(name):
    cfg = PRESETS[name]
    text = configs.dumps(cfg)
    back = configs.loads(text)
    assert back == cfg and type(back) is type(cfg)
    assert configs.dumps(back) == text  # canonical: equal configs, equal strings
    json.loads(text)  # plain JSON (no NaN tokens, no pickle)
    if hasattr(cfg, "trunk"):
        assert type(back.trunk) is type(cfg.trunk)


def test_round_trip_keeps_tuples_none_and_special_floats():
    cfg = train.TrainConfig(betas=(0.5, 0.75), grad_clip=None, ema=None)
    back = configs.decode(json.loads(json.dumps(configs.encode(cfg))))
    assert back.betas == (0.5, 0.75) and isinstance(back.betas, tuple)
    assert back.grad_clip is None and back.ema is None
    enc = configs.encode(dataclasses.replace(cfg, grad_clip=float("inf")))
    assert enc["grad_clip"] == {"__float__": "inf"}
    assert configs.decode(enc).grad_clip == float("inf")
    assert configs.encode(train.TrainConfig(steps=np.int64(7)))["steps"] == 7


def test_only_wpjax_classes_and_no_code():
    for path in ("os.system", "subprocess.Popen", "builtins.eval", "pickle.loads"):
        with pytest.raises(errors.ConfigError, match="not in the packages"):
            configs.decode({"__class__": path})
    with pytest.raises(errors.ConfigError, match="not a config dataclass"):
        configs.decode({"__class__": "wpjax.train.fit"})
    with pytest.raises(errors.ConfigError, match="no field 'nope'"):
        configs.decode({"__class__": "wpjax.train.TrainConfig", "nope": 1})
    with pytest.raises(errors.ConfigError, match="rejected"):
        configs.decode({"__class__": "wpjax.train.TrainConfig", "steps": 0})

    @dataclasses.dataclass(frozen=True)
    class Foreign:
        x: int = 1

    Foreign.__module__ = "somewhere_else"
    with pytest.raises(errors.ConfigError, match="not a wpjax config class"):
        configs.encode(Foreign())
    with pytest.raises(errors.ConfigError, match=r"config\.betas.*list"):
        configs.encode(train.TrainConfig(betas=[0.9, 0.95]))
    assert issubclass(errors.ConfigError, ValueError)


def _ds(seed=0):
    rng = np.random.default_rng(seed)
    return data.EpisodeDataset.create(rng.normal(size=(20, 3)), rng.normal(size=(20, 2)),
                                      [8, 20])


def test_dataset_digest_sees_every_training_array():
    ds = _ds()
    base = fingerprint.dataset_digest(ds)
    assert base == fingerprint.dataset_digest(_ds())
    assert (base["n_frames"], base["n_episodes"], base["obs_dim"], base["action_dim"]) == (
        20, 2, 3, 2)
    obs = np.array(ds.obs)
    obs[5, 1] += 1e-6
    changed = [
        dataclasses.replace(ds, obs=obs),
        dataclasses.replace(ds, action=np.array(ds.action)[::-1].copy()),
        dataclasses.replace(ds, episode_ends=np.array([10, 20])),
    ]
    for other in changed:
        assert fingerprint.dataset_digest(other)["sha256"] != base["sha256"]
    # state and meta do not enter training
    same = dataclasses.replace(ds, state=np.zeros((20, 1), np.float32), meta='{"x": 1}')
    assert fingerprint.dataset_digest(same) == base


def test_differences_name_the_leaf_and_numbers_compare_by_value():
    from wpjax.algos import bet

    a = {"train": configs.encode(train.TrainConfig(lr=1e-3)), "seeds": [0, 1]}
    b = {"train": configs.encode(train.TrainConfig(lr=3e-4)), "seeds": [0, 1]}
    d = fingerprint.differences(a, b)
    assert [x.path for x in d] == ["train.lr"]
    assert str(d[0]) == "train.lr: 0.001 in the checkpoint, 0.0003 asked"
    one = {"train": configs.encode(train.TrainConfig(lr=1))}
    assert not fingerprint.differences(one, {"train": configs.encode(train.TrainConfig(lr=1.0))})
    # a changed trunk class is one difference, not one per field
    p1 = {"policy": configs.encode(bet.quick())}
    p2 = {"policy": configs.encode(bet.quick_wavelet())}
    d = fingerprint.differences(p1, p2)
    assert [x.path for x in d] == ["policy.trunk"]
    assert "MinGPTConfig in the checkpoint, WaveletConfig asked" in str(d[0])
    with pytest.raises(errors.FingerprintMismatch, match="seeds: \\[0\\] in the checkpoint") as e:
        fingerprint.require_match({"seeds": [0]}, {"seeds": [1]}, run_dir="/x")
    assert "\n" not in str(e.value) and "restart=True" in str(e.value)
    assert e.value.differences[0].path == "seeds"


def test_fingerprint_digest_is_canonical():
    f1 = fingerprint.Fingerprint.create({"b": 1, "a": [1, 2]})
    f2 = fingerprint.Fingerprint.create({"a": [1, 2], "b": 1})
    assert f1.digest == f2.digest and len(f1.digest) == 64
    assert f1.digest != fingerprint.Fingerprint.create({"a": [2, 1], "b": 1}).digest
    with pytest.raises(errors.ConfigError):
        fingerprint.Fingerprint.create({"a": object()})
    info = fingerprint.software_info()
    assert info["wpjax"] and "jax" in info and "commit" in info
