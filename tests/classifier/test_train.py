"""Meta-training on a tiny real dataset: it learns (held-out tasks beat chance), resumes exactly, stops on
request, and its checkpoint feeds the evaluation table. The training commands' flags default to their
configs' defaults and the seed they accept is used."""

from __future__ import annotations

import argparse
import copy
import json
import shutil
import signal
import threading
from collections.abc import Iterator
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from common.dataset import Dataset
from services.classifier.autoencoder import AEConfig, load_autoencoder
from services.classifier.checkpoint import CheckpointError, load_state, save_state
from services.classifier.cli import config_from_args, register
from services.classifier.evaluate import eval_classifier, format_table
from services.classifier.flo import FloClassifier
from services.classifier.model import NetConfig, build
from services.classifier.train import (
    CHECKPOINT_FILE,
    RESUMABLE_CHANGES,
    STATE_FILE,
    MetaTrainConfig,
    MetaTrainResult,
    meta_train,
)

TINY = MetaTrainConfig(
    iterations=120,
    meta_batch=4,
    translate=0,  # the squares' tasks are places: shifting the image would change the label
    net=NetConfig("sim", 8, (32, 32), 32),
    test_steps=5,
    val_every=60,
    checkpoint_every=50,
    threshold_episodes=2,
)


@pytest.fixture(scope="module")
def trained(squares: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, MetaTrainResult]:
    out = tmp_path_factory.mktemp("flo-run")
    return out, meta_train(squares, out, TINY, progress=False)


def test_short_meta_training_beats_chance_on_held_out_test_tasks(
    trained: tuple[Path, MetaTrainResult], squares: Path
) -> None:
    out, result = trained
    assert result.completed and result.iteration == 120
    assert [h["iteration"] for h in result.history] == [60, 120]
    rows = {
        r.method: r
        for r in eval_classifier("arrange", out / CHECKPOINT_FILE, squares, seed=0, include_oracle=False)
    }
    print(format_table(list(rows.values())))
    flo = rows["flo"]
    assert flo.episodes == 18 and flo.tasks == 6
    assert flo.auc > 0.75 and flo.mean_task_auc > 0.75
    assert flo.accuracy > 0.65
    assert "pixel" in rows and 0.0 <= rows["pixel"].fpr <= 1.0
    assert flo.start_fires is None and flo.start_episodes == 0  # the squares record no start images
    assert (out / "flo-roc.png").stat().st_size > 1000
    assert any((out / "tb").iterdir())


def _with_starts(squares: Path, out: Path, pick: str) -> Path:
    """A copy of ``squares`` whose test tasks record a start image: one of their positives or negatives."""
    shutil.copytree(squares, out)
    manifest = json.loads((out / "manifest.json").read_text())
    for task in manifest["tasks"]:
        if task["split"] == "test":
            task["meta"]["start_image"] = task[pick][-1]
    (out / "manifest.json").write_text(json.dumps(manifest))
    return out


def test_evaluation_reports_how_often_the_start_image_fires(
    trained: tuple[Path, MetaTrainResult], squares: Path, tmp_path: Path
) -> None:
    out, _ = trained
    fires = {}
    for pick in ("positives", "negatives"):
        data = _with_starts(squares, tmp_path / pick, pick)
        png = tmp_path / "roc.png"
        rows = eval_classifier("arrange", out / CHECKPOINT_FILE, data, out_png=png, include_oracle=False)
        flo = next(r for r in rows if r.method == "flo")
        assert flo.start_episodes == flo.episodes == 18 and flo.start_fires is not None
        assert all(r.start_fires is not None and 0.0 <= r.start_fires <= 1.0 for r in rows)
        fires[pick] = flo.start_fires
        table = format_table(rows)
        assert table.splitlines()[0].split()[-1] == "start"
        assert f"{flo.start_fires:.3f}" in table.splitlines()[1]
    print(fires)
    # a start that is a goal image fires; one far from the goal seldom does
    assert fires["positives"] > 0.6 and fires["negatives"] < 0.4


def test_checkpoint_holds_weights_config_threshold_and_dataset_version(
    trained: tuple[Path, MetaTrainResult], squares: Path
) -> None:
    from common.dataset import Dataset

    out, result = trained
    clf = FloClassifier.from_checkpoint(out / CHECKPOINT_FILE)
    assert clf.meta["dataset_version"] == Dataset.open(squares).version
    assert clf.meta["train"]["iterations"] == 120 and clf.test_steps == 5
    assert 0.0 < clf.threshold < 1.0 and clf.threshold == pytest.approx(result.threshold)
    assert MetaTrainConfig.from_json(clf.meta["train"]) == TINY
    probs = clf.score(
        clf.adapt(np.asarray(Dataset.open(squares).images[:5])), np.asarray(Dataset.open(squares).images[:20])
    )
    assert probs.dtype == np.float32 and probs.shape == (20,) and ((probs >= 0) & (probs <= 1)).all()


def test_interrupted_run_resumes_to_the_same_weights(squares: Path, tmp_path: Path) -> None:
    cfg = replace(TINY, iterations=12, val_every=0, checkpoint_every=5)
    straight = meta_train(squares, tmp_path / "a", cfg, progress=False)
    first = meta_train(squares, tmp_path / "b", replace(cfg, iterations=7), progress=False)
    assert first.completed and load_state(tmp_path / "b" / STATE_FILE)["iteration"] == 7
    resumed = meta_train(squares, tmp_path / "b", cfg, progress=False)
    assert straight.iteration == resumed.iteration == 12
    a = load_state(tmp_path / "a" / STATE_FILE)
    b = load_state(tmp_path / "b" / STATE_FILE)
    for k, v in a["params"].items():
        torch.testing.assert_close(b["params"][k], v, rtol=0, atol=1e-6)


def test_feature_aux_loss_trains_its_probe_and_resumes_exactly(squares: Path, tmp_path: Path) -> None:
    """Pretraining's target, kept beside the query loss: its linear layer goes on learning and is saved in
    the state, with its own random streams, so that an interrupted run resumes to the same weights."""
    cfg = replace(
        TINY,
        iterations=8,
        val_every=0,
        checkpoint_every=4,
        feature_pretrain_iterations=5,
        feature_aux_weight=1.0,
    )
    straight = meta_train(squares, tmp_path / "a", cfg, progress=False)
    assert straight.completed
    meta_train(squares, tmp_path / "b", replace(cfg, iterations=3), progress=False)
    early = load_state(tmp_path / "b" / STATE_FILE)["aux_probe"]
    assert meta_train(squares, tmp_path / "b", cfg, progress=False).iteration == 8
    a, b = load_state(tmp_path / "a" / STATE_FILE), load_state(tmp_path / "b" / STATE_FILE)
    assert not torch.equal(early["weight"], b["aux_probe"]["weight"])
    for k, v in [*a["params"].items(), *a["aux_probe"].items()]:
        torch.testing.assert_close({**b["params"], **b["aux_probe"]}[k], v, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="feature_aux_weight must be >= 0"):
        meta_train(squares, tmp_path / "c", replace(cfg, feature_aux_weight=-1.0), progress=False)


def test_stop_event_saves_state_and_changed_settings_are_refused(squares: Path, tmp_path: Path) -> None:
    stop = threading.Event()
    stop.set()
    result = meta_train(squares, tmp_path, replace(TINY, iterations=5), stop_event=stop, progress=False)
    assert not result.completed and result.checkpoint is None and result.iteration == 0
    assert (tmp_path / STATE_FILE).exists() and not (tmp_path / CHECKPOINT_FILE).exists()
    with pytest.raises(CheckpointError, match="inner_lr"):
        meta_train(squares, tmp_path, replace(TINY, iterations=5, inner_lr=0.3), progress=False)
    # A state from code that built another network (e.g. before input standardisation) is not resumed.
    state = load_state(tmp_path / STATE_FILE)
    save_state(tmp_path / STATE_FILE, {**state, "net": "{}"})
    with pytest.raises(CheckpointError, match="network"):
        meta_train(squares, tmp_path, replace(TINY, iterations=5), progress=False)


def test_old_states_resume_only_without_own_negatives(squares: Path, tmp_path: Path) -> None:
    """A state saved before ``own_negatives_fraction`` existed drew none: it reads as 0.0, so it resumes
    with that and is refused with the new default, which changes what is learned."""
    assert MetaTrainConfig().own_negatives_fraction == 0.5
    assert "own_negatives_fraction" not in RESUMABLE_CHANGES
    stop = threading.Event()
    stop.set()
    meta_train(squares, tmp_path, replace(TINY, iterations=5), stop_event=stop, progress=False)
    state = load_state(tmp_path / STATE_FILE)
    old = json.loads(state["config"])
    del old["own_negatives_fraction"], old["similar_negatives_fraction"]
    assert MetaTrainConfig.from_json(old).own_negatives_fraction == 0.0
    assert MetaTrainConfig.from_json(old).similar_negatives_fraction == 0.0
    save_state(tmp_path / STATE_FILE, {**state, "config": json.dumps(old)})
    with pytest.raises(CheckpointError, match="own_negatives_fraction"):
        meta_train(squares, tmp_path, replace(TINY, iterations=5), progress=False)
    cfg = replace(TINY, iterations=5, val_every=0, own_negatives_fraction=0.0)
    assert meta_train(squares, tmp_path, cfg, progress=False).iteration == 5


def test_threshold_chosen_on_own_negatives_and_rechosen_on_a_finished_resume(
    squares: Path, tmp_path: Path
) -> None:
    """``threshold_own_negatives`` only changes the final choice, so a finished state resumes with another
    share (``flo mine`` resumes rounds trained before it existed) to the same weights and a threshold chosen
    on episodes whose negatives are that share of the validation tasks' own."""
    from services.classifier.baselines import FloMetric
    from services.classifier.episodes import EpisodeSampler
    from services.classifier.evaluate import score_episodes
    from services.classifier.reward import choose_threshold

    cfg = replace(TINY, iterations=6, val_every=0, checkpoint_every=6)
    plain = meta_train(squares, tmp_path, cfg, progress=False)
    assert plain.checkpoint is not None
    before = FloClassifier.from_checkpoint(plain.checkpoint)
    assert before.meta["threshold_own_negatives"] == 0.0
    plain.checkpoint.unlink()
    hard = replace(cfg, threshold_own_negatives=1.0)
    result = meta_train(squares, tmp_path, hard, progress=False)
    assert result.completed and result.iteration == 6 and result.checkpoint is not None
    clf = FloClassifier.from_checkpoint(result.checkpoint)
    assert clf.meta["threshold_own_negatives"] == 1.0
    assert clf.threshold != before.threshold  # chosen on other episodes
    for k, v in before.params.items():
        assert torch.equal(clf.params[k], v), k
    ds = Dataset.open(squares)
    sampler = EpisodeSampler(ds, ds.tasks("val"), cfg.k_shot)
    episodes = sampler.eval_episodes(np.random.default_rng([cfg.seed, 2]), cfg.threshold_episodes, 1.0)
    for ep, task in zip(episodes[:: cfg.threshold_episodes], sampler.tasks, strict=True):
        n_own = min(len(sampler.own_negatives(task)), int((ep.labels == 0).sum()))
        assert n_own and np.isin(ep.query[ep.labels == 0], task.negatives).sum() >= n_own
    v = score_episodes(lambda _t: FloMetric(clf), ds.images, episodes, {})
    assert clf.threshold == pytest.approx(choose_threshold(v.scores, v.labels, seed=cfg.seed).threshold)
    with pytest.raises(ValueError, match="threshold_own_negatives"):
        meta_train(squares, tmp_path / "bad", replace(cfg, threshold_own_negatives=1.5), progress=False)


def test_until_auc_finishes_at_the_first_validation_that_reaches_it(squares: Path, tmp_path: Path) -> None:
    cfg = replace(TINY, iterations=1000, val_every=10, until_auc=0.0)
    result = meta_train(squares, tmp_path, cfg, progress=False)
    assert result.completed and result.iteration == 10
    assert (tmp_path / CHECKPOINT_FILE).exists()
    assert [h["iteration"] for h in result.history] == [10] and result.history[0]["elapsed_s"] > 0


def test_rate_schedule_applies_from_its_drop_and_may_change_on_resume(squares: Path, tmp_path: Path) -> None:
    cfg = replace(TINY, iterations=6, val_every=0, checkpoint_every=0, lr_drops=(6,), lr_drop_factor=0.0)
    assert [cfg.lr_at(i) for i in (0, 5, 6, 9)] == [cfg.meta_lr] * 2 + [0.0] * 2
    meta_train(squares, tmp_path, cfg, progress=False)
    at_drop = load_state(tmp_path / STATE_FILE)["params"]
    # resumed with a longer run and the same drop: a zero rate from iteration 6 on leaves the weights alone
    meta_train(squares, tmp_path, replace(cfg, iterations=10), progress=False)
    after = load_state(tmp_path / STATE_FILE)
    assert after["iteration"] == 10
    for k, v in at_drop.items():
        torch.testing.assert_close(after["params"][k], v, rtol=0, atol=0)
    # and a changed schedule is taken up on resume: the weights move again
    meta_train(squares, tmp_path, replace(cfg, iterations=12, lr_drops=()), progress=False)
    moved = load_state(tmp_path / STATE_FILE)["params"]
    assert any(not torch.equal(moved[k], v) for k, v in at_drop.items())


def test_learned_step_sizes_train_resume_and_round_trip(squares: Path, tmp_path: Path) -> None:
    cfg = replace(TINY, iterations=8, val_every=4, checkpoint_every=4, learn_inner_lr=True)
    straight = meta_train(squares, tmp_path / "a", cfg, progress=False)
    meta_train(squares, tmp_path / "b", replace(cfg, iterations=4), progress=False)
    meta_train(squares, tmp_path / "b", cfg, progress=False)
    a, b = load_state(tmp_path / "a" / STATE_FILE), load_state(tmp_path / "b" / STATE_FILE)
    for k, v in a["inner_lrs"].items():
        torch.testing.assert_close(b["inner_lrs"][k], v, rtol=0, atol=1e-6)
        assert not torch.allclose(v, torch.full_like(v, cfg.inner_lr))  # they were learned
    assert straight.checkpoint is not None
    clf = FloClassifier.from_checkpoint(straight.checkpoint)
    assert clf.lrs is not None and set(clf.lrs) == set(clf.params)
    for k, v in a["inner_lrs"].items():
        torch.testing.assert_close(clf.lrs[k], v)
    # a run without learned step sizes cannot resume this state
    with pytest.raises(CheckpointError, match="learn_inner_lr"):
        meta_train(squares, tmp_path / "a", replace(cfg, iterations=10, learn_inner_lr=False), progress=False)


def test_init_from_starts_at_a_checkpoints_parameters(squares: Path, tmp_path: Path) -> None:
    cfg = replace(TINY, iterations=6, val_every=0, learn_inner_lr=True)
    first = meta_train(squares, tmp_path / "a", cfg, progress=False)
    assert first.checkpoint is not None
    source = FloClassifier.from_checkpoint(first.checkpoint)
    assert source.lrs is not None
    cfg = replace(cfg, meta_lr=0.0, init_from=str(first.checkpoint))
    meta_train(squares, tmp_path / "b", cfg, progress=False)  # a zero rate keeps the initialisation
    state = load_state(tmp_path / "b" / STATE_FILE)
    for k, v in state["params"].items():
        torch.testing.assert_close(v, source.params[k], rtol=0, atol=0)
        torch.testing.assert_close(state["inner_lrs"][k], source.lrs[k], rtol=0, atol=0)
    other = replace(cfg, net=NetConfig("sim", 4, (32, 32), 32))
    with pytest.raises(CheckpointError, match="network"):
        meta_train(squares, tmp_path / "c", other, progress=False)
    # a net with pairs beside its points starts as the checkpoint's net without them
    points = replace(cfg, net=NetConfig("arrange", 8, (16,), 32), init_from=None, iterations=2)
    points_ckpt = meta_train(squares, tmp_path / "points", points, progress=False).checkpoint
    assert points_ckpt is not None
    paired = replace(points, net=replace(points.net, pairs=4), init_from=str(points_ckpt))
    meta_train(squares, tmp_path / "paired", paired, progress=False)
    source = FloClassifier.from_checkpoint(points_ckpt)
    state = load_state(tmp_path / "paired" / STATE_FILE)
    assert source.lrs is not None
    for k, v in source.params.items():
        if k == "head.0.weight":  # widened by the 4 pair features, which enter at zero weight
            assert torch.equal(state["params"][k][:, :16], v) and not state["params"][k][:, 16:].any()
            rates = state["inner_lrs"][k]
            assert torch.equal(rates[:, :16], source.lrs[k])
            torch.testing.assert_close(rates[:, 16:], source.lrs[k].mean(dim=1, keepdim=True).expand(-1, 4))
        else:
            assert torch.equal(state["params"][k], v), k
    assert any(k.startswith("pairs.") for k in state["params"])
    grown, plain = build(paired.net), build(points.net)
    grown.load_state_dict(state["params"])
    plain.load_state_dict(source.params)
    images = torch.rand(3, 3, 32, 32) * 255
    torch.testing.assert_close(grown(images), plain(images))
    # a resumed run does not read its init checkpoint again, so it may be gone
    first.checkpoint.unlink()
    assert meta_train(squares, tmp_path / "b", replace(cfg, iterations=8), progress=False).iteration == 8


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    return parser


def test_meta_train_flags_default_to_the_config_and_each_sets_its_field() -> None:
    parser = _parser()
    assert config_from_args(MetaTrainConfig, parser.parse_args(["meta-train", "rope"])) == MetaTrainConfig()
    assert config_from_args(AEConfig, parser.parse_args(["train-ae", "rope"])) == AEConfig()
    argv = (
        "--seed 3 --iterations 7 --first-order --val-every 2 --checkpoint-every 3 --threads 2 --test-steps 4"
    )
    argv += " --meta-lr 0.01 --lr-drop-at 5 6 --lr-drop-factor 0.5 --vgg v.npz --learn-inner-lr"
    argv += " --init-from c.safetensors --until-auc 0.9 --own-negatives-fraction 0.25"
    args = parser.parse_args(["meta-train", "rope", *argv.split()])
    assert config_from_args(MetaTrainConfig, args) == MetaTrainConfig(
        seed=3,
        iterations=7,
        first_order=True,
        val_every=2,
        checkpoint_every=3,
        num_threads=2,
        test_steps=4,
        meta_lr=0.01,
        lr_drops=(5, 6),
        lr_drop_factor=0.5,
        vgg_path="v.npz",
        learn_inner_lr=True,
        init_from="c.safetensors",
        until_auc=0.9,
        own_negatives_fraction=0.25,
    )
    # Every other meta-train flag is named after a field, so none is silently left out of the config (--filters,
    # --peaks, --pairs, --pairs-pool, --window, --centre and --view-mask set the net).
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    flags = {a.dest for a in sub.choices["meta-train"]._actions if a.option_strings}
    assert flags - {f.name for f in fields(MetaTrainConfig)} == {
        "help",
        "data",
        "runs",
        "filters",
        "peaks",
        "pairs",
        "pairs_pool",
        "window",
        "centre",
        "view_mask",
    }
    assert "(default: 50000)" in sub.choices["meta-train"].format_help()


@pytest.fixture
def keep_signal_handlers() -> Iterator[None]:
    """The training commands install SIGINT/SIGTERM handlers; put pytest's back afterwards."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, handler in saved.items():
        signal.signal(s, handler)


@pytest.mark.usefixtures("keep_signal_handlers")
def test_train_ae_uses_its_seed(squares: Path, tmp_path: Path) -> None:
    weights = []
    for seed in ("1", "2", "1"):
        runs = tmp_path / f"seed{seed}"
        argv = ["train-ae", "arrange", "--data", str(squares), "--runs", str(runs), "--iterations", "2"]
        args = _parser().parse_args([*argv, "--seed", seed])
        assert args.func(args) == 0
        ae, meta = load_autoencoder(runs / "arrange" / "ae.safetensors")
        assert meta["config"]["seed"] == int(seed)  # type: ignore[index]
        weights.append(ae.state_dict())
    one, two, again = weights
    assert any(not torch.equal(one[k], two[k]) for k in one)
    assert all(torch.equal(one[k], again[k]) for k in one)


def test_feature_pretraining_names_concepts_and_leaves_the_head(squares: Path, tmp_path: Path) -> None:
    """The conv layers learn to tell the training tasks apart (each squares task is its own concept: a
    place); the head keeps its initialisation; a fresh run with it meta-trains as usual."""
    from services.classifier.model import build
    from services.classifier.pretrain import concept_labels, pretrain_features

    ds = Dataset.open(squares)
    images, labels, names = concept_labels(ds)
    assert len(names) == len(ds.tasks("train")) and len(images) == len(labels)
    net = build(TINY.net, seed=0)
    head, convs = copy.deepcopy(net.head.state_dict()), copy.deepcopy(net.convs.state_dict())
    accuracy = pretrain_features(net, ds, 150, seed=0, brightness=(1.0, 1.0), translate=0, progress=False)
    assert accuracy > 3.0 / len(names)  # chance is 1 / 24
    assert all(torch.equal(v, net.head.state_dict()[k]) for k, v in head.items())
    assert not all(torch.equal(v, net.convs.state_dict()[k]) for k, v in convs.items())
    # the same seed pretrains to the same conv layers, whatever torch's global generator holds
    twins = [build(TINY.net, seed=0) for _ in range(2)]
    for twin, global_seed in zip(twins, (1, 2), strict=True):
        torch.manual_seed(global_seed)
        pretrain_features(twin, ds, 3, seed=0, brightness=(1.0, 1.0), translate=0, progress=False)
    for k, v in twins[0].convs.state_dict().items():
        assert torch.equal(v, twins[1].convs.state_dict()[k]), k
    cfg = replace(TINY, iterations=4, val_every=0, feature_pretrain_iterations=20)
    assert meta_train(squares, tmp_path, cfg, progress=False).completed


def test_position_pretraining_places_each_colour_and_shape(tmp_path: Path) -> None:
    """Arrangement: the labels are the pair's table positions, by colour and by shape, only where that
    attribute is one object's and the image has no distractors; the regression learns them (its error falls
    well below the error of knowing nothing) and the head keeps its initialisation."""
    from services.actors.datagen.runner import generate
    from services.classifier.model import build
    from services.classifier.pretrain import POSITION_SCALE, position_labels, pretrain_features

    counts = {"train_tasks": 4, "val_tasks": 0, "test_tasks": 0, "relations_per_pair": 2}
    ds = Dataset.open(
        generate(
            "arrange",
            tmp_path / "ds",
            counts=counts | {"positives": 8, "negatives": 12},
            seed=3,
            workers=1,
            progress=False,
        )
    )
    images, targets, mask, attributes = position_labels(ds)
    assert len(images) > 0 and all(ds.states[i][-1] == 0 for i in images)
    pair = {
        int(i): (t.meta["a"], t.meta["b"]) for t in ds.tasks("train") for i in (*t.positives, *t.negatives)
    }
    for row, i in enumerate(images):
        (colour_a, shape_a), (colour_b, shape_b) = (name.split("_") for name in pair[int(i)])
        expect = {f"colour:{colour_a}": 0, f"colour:{colour_b}": 2} if colour_a != colour_b else {}
        expect |= {f"shape:{shape_a}": 0, f"shape:{shape_b}": 2} if shape_a != shape_b else {}
        assert {attributes[k] for k in np.flatnonzero(mask[row])} == set(expect)
        for name, at in expect.items():
            got = targets[row, attributes.index(name)] * POSITION_SCALE
            np.testing.assert_allclose(got, ds.states[i][at : at + 2], rtol=1e-5)

    net = build(NetConfig(arch="arrange", filters=8, fc=(16,)), seed=0)
    head = copy.deepcopy(net.head.state_dict())
    error = pretrain_features(
        net, ds, 150, seed=0, brightness=(1.0, 1.0), translate=0, progress=False, target="position"
    )
    spread = float(np.linalg.norm(targets - targets[mask].mean(0), axis=-1)[mask].mean()) * POSITION_SCALE
    assert error < 0.6 * spread
    assert all(torch.equal(v, net.head.state_dict()[k]) for k, v in head.items())
    with pytest.raises(ValueError, match="pretraining target"):
        pretrain_features(net, ds, 1, seed=0, brightness=(1.0, 1.0), translate=0, target="colour")
    # "shape": only the shapes' columns, every image's channels in a random order
    shapes = np.array([name.startswith("shape:") for name in attributes])
    rows = targets[:, shapes][mask[:, shapes]]
    spread = float(np.linalg.norm(rows - rows.mean(0), axis=-1).mean()) * POSITION_SCALE
    net = build(NetConfig(arch="arrange", filters=8, fc=(16,)), seed=0)
    error = pretrain_features(
        net, ds, 150, seed=0, brightness=(1.0, 1.0), translate=0, progress=False, target="shape"
    )
    assert error < spread
    # "shape+colour": shapes from the permuted copy, colours from the image as it is
    from services.classifier.pretrain import probe_target

    both = probe_target(ds, "shape+colour", translate=0)
    assert both.outputs == 2 * len(attributes) and both.permuted.tolist() == np.repeat(shapes, 2).tolist()
    assert not probe_target(ds, "position", translate=0).permuted.any()
    net = build(NetConfig(arch="arrange", filters=8, fc=(16,)), seed=0)
    spread = float(np.linalg.norm(targets - targets[mask].mean(0), axis=-1)[mask].mean()) * POSITION_SCALE
    error = pretrain_features(
        net, ds, 150, seed=0, brightness=(1.0, 1.0), translate=0, progress=False, target="shape+colour"
    )
    assert error < spread


def test_same_colour_tasks_are_the_arrangement_pairs_of_one_colour(squares: Path, tmp_path: Path) -> None:
    from common.domains.arrange import one_colour
    from services.classifier.train import same_colour_tasks

    assert one_colour({"a": "blue_cylinder", "b": "blue_prism"})
    assert not one_colour({"a": "blue_cylinder", "b": "green_cube"})
    with pytest.raises(ValueError, match="not <colour>_<shape>"):
        one_colour({"a": "cylinder", "b": "blue_prism"})
    with pytest.raises(ValueError, match="objects a and b"):  # the squares' goals are places, not pairs
        same_colour_tasks(Dataset.open(squares))
    with pytest.raises(ValueError, match="objects a and b"):
        meta_train(squares, tmp_path / "a", replace(TINY, same_colour_task_fraction=0.5), progress=False)
    with pytest.raises(ValueError, match=r"same_colour_task_fraction must be in \(0, 1\], got 1.5"):
        meta_train(squares, tmp_path / "a", replace(TINY, same_colour_task_fraction=1.5), progress=False)
    cfg = replace(TINY, iterations=3, val_every=0, permute_colours=True)
    assert meta_train(squares, tmp_path / "b", cfg, progress=False).completed


@pytest.mark.parametrize(
    ("extra", "said"),
    [
        (["--pairs-pool", "max"], "--pairs-pool is for a net with --pairs"),
        (["--pairs", "4", "--peaks", "2"], "not with --peaks"),
        (["--window", "1", "--peaks", "2"], "--window is a positive width"),
        (["--window", "-1"], "--window is a positive width"),
    ],
)
def test_meta_train_refuses_readout_flags_that_do_not_fit(
    squares: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], said: str
) -> None:
    argv = ["meta-train", "arrange", "--data", str(squares), "--runs", str(tmp_path), "--iterations", "1"]
    args = _parser().parse_args([*argv, *extra])
    assert args.func(args) == 2
    assert said in capsys.readouterr().err
    assert not (tmp_path / "arrange").exists()
