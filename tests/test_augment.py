"""Crop augmentation: the ground truth stays exact after cropping either view."""

from __future__ import annotations

import numpy as np
import pytest

from impcli.datasets.cache import build_cache, load_cache
from impcli.geometry.epipolar import (
    essential_from_pose,
    fundamental_from_essential,
    normalize_F,
    sampson_distance,
)
from impcli.models.imp import IMPConfig
from impcli.training.augment import crop_view, random_crop, random_window
from impcli.training.trainer import TrainConfig, Trainer


@pytest.fixture(scope="module")
def real_pair(tmp_path_factory, texture_dir) -> dict:
    root = tmp_path_factory.mktemp("augment")
    build_cache(root, 0, 1, texture_dir=texture_dir, progress=False, max_keypoints=512)
    return load_cache(root)[0]


def _F(pair: dict) -> np.ndarray:
    return fundamental_from_essential(essential_from_pose(pair["R"], pair["t"]), pair["K0"], pair["K1"])


def _gt_sampson(pair: dict) -> np.ndarray:
    m = pair["matches"]
    return sampson_distance(_F(pair), pair["keypoints0"][m[:, 0]].astype(np.float64),
                            pair["keypoints1"][m[:, 1]].astype(np.float64))


def test_crop_moves_keypoints_and_principal_point_together(real_pair) -> None:
    window = np.array([100.0, 60.0, 400.0, 300.0])
    cropped = crop_view(real_pair, 1, window)
    k = cropped["keypoints1"]
    assert len(k) < len(real_pair["keypoints1"])
    assert (k >= 0).all() and (k[:, 0] < 400).all() and (k[:, 1] < 300).all()
    assert tuple(cropped["image_size1"]) == (400, 300)
    assert cropped["K1"][0, 2] == pytest.approx(real_pair["K1"][0, 2] - 100)
    assert cropped["K1"][1, 2] == pytest.approx(real_pair["K1"][1, 2] - 60)
    np.testing.assert_array_equal(cropped["K0"], real_pair["K0"])
    np.testing.assert_array_equal(cropped["keypoints0"], real_pair["keypoints0"])
    # F of the cropped pair is T1^-T F T0^-1 with T1 the shift by (-100, -60), T0 the identity.
    T1_inv = np.array([[1.0, 0, 100], [0, 1, 60], [0, 0, 1]])
    np.testing.assert_allclose(normalize_F(_F(cropped)), normalize_F(T1_inv.T @ _F(real_pair)), atol=1e-9)


def test_crop_keeps_every_surviving_match_exact(real_pair) -> None:
    rng = np.random.default_rng(3)
    m = real_pair["matches"]
    before = {tuple(a): tuple(b) for a, b in zip(real_pair["keypoints0"][m[:, 0]], real_pair["keypoints1"][m[:, 1]])}
    error_before = dict(zip(map(tuple, real_pair["keypoints0"][m[:, 0]]), _gt_sampson(real_pair)))
    for _ in range(5):
        cropped = random_crop(real_pair, 0.6, rng)
        m = cropped["matches"]
        assert 0 < len(m) < len(real_pair["matches"])
        # The same keypoints, shifted by their windows, are still matched to each other.
        k0, k1 = cropped["keypoints0"][m[:, 0]], cropped["keypoints1"][m[:, 1]]
        shift0 = real_pair["K0"][:2, 2] - cropped["K0"][:2, 2]
        shift1 = real_pair["K1"][:2, 2] - cropped["K1"][:2, 2]
        originals = k0 + shift0.astype(np.float32)
        for a, b in zip(originals, k1 + shift1.astype(np.float32)):
            assert before[tuple(a)] == tuple(b)
        # Epipolar errors under the cropped intrinsics are those of the uncropped pair.
        expected = [error_before[tuple(a)] for a in originals]
        np.testing.assert_allclose(_gt_sampson(cropped), expected, rtol=1e-6, atol=1e-6)
        assert not cropped["unmatched0"][m[:, 0]].any() and not cropped["unmatched1"][m[:, 1]].any()
        for v in (0, 1):
            assert len(cropped[f"keypoints{v}"]) == len(cropped[f"scores{v}"]) == len(cropped[f"descriptors{v}"]) \
                == len(cropped[f"unmatched{v}"])


def test_random_windows_fit_the_image_and_keep_its_aspect() -> None:
    rng = np.random.default_rng(0)
    xs = []
    for _ in range(200):
        x, y, w, h = random_window(np.array([640, 480]), 0.6, rng)
        assert 0 <= x and x + w <= 640 and 0 <= y and y + h <= 480
        assert 384 <= w <= 640 and abs(w / h - 640 / 480) < 0.01
        xs.append(x)
    assert max(xs) > 150  # windows do move
    with pytest.raises(ValueError):
        random_crop({}, 0.0, rng)


def test_trainer_crops_only_when_asked(real_pair, tmp_path) -> None:
    def trainer(p: float) -> Trainer:
        cfg = TrainConfig(train_dir="unused", out_dir=str(tmp_path / str(p)), threads=1, crop_probability=p,
                          model=IMPConfig(num_blocks=1))
        return Trainer(cfg, [real_pair], log=lambda s: None)

    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    assert trainer(0.0)._maybe_crop(real_pair, rng) is real_pair
    assert rng.bit_generator.state == state  # without cropping, training draws exactly as before
    always = trainer(1.0)
    sizes = {tuple(always._maybe_crop(real_pair, rng)["image_size1"]) for _ in range(10)}
    assert len(sizes) > 2  # every draw crops, to a different window
    batch = always._batch([real_pair], rng)
    assert batch["keypoints0"].shape[0] == 4
