"""Checkpoint files: round trips, refusal of foreign files, atomic writes, no pickle."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from services.classifier import checkpoint
from services.classifier.checkpoint import (
    CheckpointError,
    load_state,
    load_tensors,
    save_state,
    save_tensors,
)
from services.classifier.flo import FloClassifier
from services.classifier.maml import InnerConfig
from services.classifier.model import NetConfig, build, params_of


def _meta(net_cfg: NetConfig) -> dict[str, object]:
    return {
        "domain": "rope",
        "dataset_version": "rope-g1-s0-abcdef12",
        "net": asdict(net_cfg),
        "inner": {"lr": 0.3, "reduction": "mean", "clip": 80.0},
        "test_steps": 4,
        "threshold": 0.8,
        "train": {"k_shot": 5},
    }


def test_classifier_checkpoint_round_trip_gives_identical_predictions(tmp_path: Path) -> None:
    cfg = NetConfig("sim", 8, (16, 16), 32)
    net = build(cfg, seed=5)
    path = save_tensors(tmp_path / "flo.safetensors", params_of(net), _meta(cfg))
    clf = FloClassifier.from_checkpoint(path)
    assert clf.threshold == 0.8 and clf.test_steps == 4 and clf.inner == InnerConfig(0.3, "mean", 80.0)
    assert clf.meta["dataset_version"] == "rope-g1-s0-abcdef12"
    images = np.random.default_rng(0).integers(0, 256, (6, 32, 32, 3), dtype=np.uint8)
    reference = FloClassifier(net, {k: v.detach() for k, v in params_of(net).items()}, clf.inner, 4, 0.8)
    a, b = clf.adapt(images[:5]), reference.adapt(images[:5])
    np.testing.assert_allclose(clf.score(a, images), reference.score(b, images), rtol=1e-6)
    assert [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


def test_checkpoint_without_standardize_field_loads_as_a_raw_input_net(tmp_path: Path) -> None:
    cfg = NetConfig("sim", 8, (16,), 32, standardize="none")
    meta = _meta(cfg)
    del meta["net"]["standardize"]  # type: ignore[attr-defined]
    path = save_tensors(tmp_path / "old.safetensors", params_of(build(cfg)), meta)
    assert FloClassifier.from_checkpoint(path).net.config.standardize == "none"


def test_foreign_and_damaged_files_are_refused(tmp_path: Path) -> None:
    plain = tmp_path / "plain.safetensors"
    save_file({"w": torch.zeros(2)}, str(plain))
    with pytest.raises(CheckpointError, match="metadata"):
        load_tensors(plain)
    other = save_tensors(tmp_path / "ae.safetensors", {"w": torch.zeros(2)}, {}, kind="flo-autoencoder")
    with pytest.raises(CheckpointError, match="format"):
        load_tensors(other)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        load_tensors(junk)


def test_training_state_round_trips_through_weights_only_load(tmp_path: Path) -> None:
    net = build(NetConfig("arrange", 4, (8,), 16))
    opt = torch.optim.Adam(net.parameters())
    net(torch.rand(2, 3, 16, 16)).sum().backward()
    opt.step()
    rng = np.random.default_rng(3)
    state = {
        "iteration": 7,
        "params": net.state_dict(),
        "optimizer": opt.state_dict(),
        "numpy_rng": json.dumps(rng.bit_generator.state),
        "torch_rng": torch.Generator().manual_seed(1).get_state(),
    }
    path = save_state(tmp_path / "state.pt", state)
    back = load_state(path)
    assert back["iteration"] == 7
    for k, v in net.state_dict().items():
        assert torch.equal(back["params"][k], v)
    opt2 = torch.optim.Adam(build(NetConfig("arrange", 4, (8,), 16)).parameters())
    opt2.load_state_dict(back["optimizer"])
    rng2 = np.random.default_rng()
    rng2.bit_generator.state = json.loads(back["numpy_rng"])
    assert rng2.integers(1 << 30) == rng.integers(1 << 30)


def test_a_failed_save_keeps_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "x.safetensors"
    save_tensors(target, {"w": torch.ones(2)}, {})

    def fail(tensors: object, filename: str | Path, metadata: object = None) -> None:
        Path(filename).write_bytes(b"half")
        raise RuntimeError("disk full")

    monkeypatch.setattr(checkpoint, "save_file", fail)
    with pytest.raises(RuntimeError):
        save_tensors(target, {"w": torch.zeros(2)}, {})
    assert load_tensors(target)[0]["w"].tolist() == [1.0, 1.0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.safetensors"]


def test_int4_storage_packs_large_matrices_and_restores_them_to_within_one_step(tmp_path: Path) -> None:
    gen = torch.Generator().manual_seed(0)
    tensors = {
        "big": torch.randn(300, 256, generator=gen) * 0.02,  # 76,800 weights: 4 bits
        "odd": torch.randn(1000, 200, generator=gen),  # 200 = 8 x 25: groups of 8
        "small": torch.randn(64, 27, generator=gen),  # stays float16
        "bias": torch.randn(300, generator=gen),
    }
    path = save_tensors(
        tmp_path / "ae.safetensors", tensors, {"note": "x"}, kind="flo-autoencoder", int4=True
    )
    with checkpoint.safe_open(str(path), framework="pt") as f:
        stored = set(f.keys())
    assert {"big#q4", "big#q4scale", "odd#q4", "small", "bias"} <= stored and "big" not in stored
    back, meta = load_tensors(path, kind="flo-autoencoder")
    assert meta["note"] == "x" and set(back) == set(tensors)
    for name, value in tensors.items():
        assert back[name].shape == value.shape and back[name].is_floating_point()
    for name, group in (("big", 32), ("odd", 8)):
        w = tensors[name]
        step = w.reshape(w.shape[0], -1, group).abs().amax(dim=2, keepdim=True) / 7
        err = (back[name] - w).abs().reshape(w.shape[0], -1, group)
        assert bool((err <= step / 2 + 1e-3 * step.abs() + 1e-7).all())  # rounding: half a step at most
    assert torch.allclose(back["small"].float(), tensors["small"], atol=1e-2)
    assert path.stat().st_size < 0.4 * 2 * sum(v.numel() for v in tensors.values())  # well under float16


def test_a_4_bit_tensor_without_its_scales_is_refused(tmp_path: Path) -> None:
    packed, _ = checkpoint.quantize_int4(torch.randn(4, 64))
    bare = tmp_path / "bare.safetensors"
    save_file({"w#q4": packed}, str(bare), metadata={"flo": json.dumps({"format": "flo-classifier"})})
    with pytest.raises(CheckpointError, match="no scales"):
        load_tensors(bare)
