"""Pixel, autoencoder and oracle goal metrics on simple inputs, and cascades of goals."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.classifier.autoencoder import AEConfig, load_autoencoder, reconstruction_mse, train_autoencoder
from services.classifier.baselines import AEMetric, ArrangeOracle, PixelMetric, RopeOracle


def _square(x: int, y: int, value: int = 255, size: int = 32) -> np.ndarray:
    img = np.zeros((size, size, 3), np.uint8)
    img[y : y + 4, x : x + 4] = value
    return img


def test_pixel_distance_is_the_min_l2_over_the_goal_images() -> None:
    metric = PixelMetric()
    goals = np.stack([_square(2, 2), _square(20, 20)])
    goal = metric.adapt(goals)
    obs = np.stack([_square(20, 20), _square(2, 2), _square(11, 11), np.zeros((32, 32, 3), np.uint8)])
    s = metric.score(goal, obs)
    assert s.distance is not None
    np.testing.assert_allclose(s.distance[:2], 0.0, atol=1e-5)
    # A square elsewhere: 16 pixels x 3 channels differ by 1 in two places -> sqrt(96); blank -> sqrt(48).
    np.testing.assert_allclose(s.distance[2:], [np.sqrt(96), np.sqrt(48)], rtol=1e-5)
    np.testing.assert_array_equal(s.reward, -s.distance)
    np.testing.assert_array_equal(s.confidence, s.reward)


def test_rope_oracle_ignores_translation_and_rope_direction() -> None:
    t = np.linspace(0, 0.55, 12)
    straight = np.stack([t, np.zeros(12)], 1)
    bent = np.stack([t, 0.2 * np.sin(4 * t)], 1)
    oracle = RopeOracle()
    goal = oracle.adapt(np.stack([straight.reshape(-1)]))
    obs = np.stack(
        [(straight + np.array([0.1, -0.2])).reshape(-1), straight[::-1].reshape(-1), bent.reshape(-1)]
    )
    d = oracle.score(goal, obs).distance
    assert d is not None
    np.testing.assert_allclose(d[:2], 0.0, atol=1e-9)
    assert d[2] > 0.01


def test_arrange_oracle_infers_the_relation_and_is_zero_inside_it() -> None:
    # a to the right of b by 0.15 m, at different places on the table.
    goals = np.array([[0.15, 0.0, 0.0, 0.0], [0.05, 0.1, -0.1, 0.1], [0.1, -0.1, -0.05, -0.1]])
    oracle = ArrangeOracle()
    relation = oracle.adapt(goals)
    assert relation == "right"
    s = oracle.score(relation, np.array([[0.2, 0.05, 0.05, 0.05], [-0.15, 0.0, 0.0, 0.0]]))
    assert s.distance is not None and s.distance[0] == 0.0 and s.distance[1] > 0.1


def test_autoencoder_trains_on_the_meta_training_split_and_gives_latent_distances(
    squares: Path, tmp_path: Path
) -> None:
    from common.dataset import Dataset

    path = train_autoencoder(
        squares, tmp_path / "ae.safetensors", AEConfig(iterations=40, batch_size=32), progress=False
    )
    ae, meta = load_autoencoder(path)
    ds = Dataset.open(squares)
    assert meta["dataset_version"] == ds.version and meta["iterations"] == 40
    untrained = train_autoencoder(
        squares, tmp_path / "ae0.safetensors", AEConfig(iterations=0), progress=False
    )
    test_images = np.asarray(ds.images[[i for t in ds.tasks("test") for i in t.positives[:3]]])
    before = reconstruction_mse(load_autoencoder(untrained)[0], test_images)
    assert reconstruction_mse(ae, test_images) < 0.7 * before
    metric = AEMetric(ae)
    images = np.asarray(ds.images[:6])
    goal = metric.adapt(images[:2])
    d = metric.score(goal, images).distance
    assert d is not None and d.shape == (6,)
    np.testing.assert_allclose(d[:2], 0.0, atol=1e-4)
    assert (d[2:] > 0).all()
