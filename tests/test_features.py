"""Feature extractors: RootSIFT, SuperPoint, their registry and the weight-file lookup."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import impcli.weights
from impcli import ImpError
from impcli.features import EXTRACTORS, get_extractor
from impcli.features.base import Features
from impcli.features.rootsift import RootSIFT, root_sift
from impcli.features.superpoint import (
    SuperPoint,
    SuperPointNet,
    find_superpoint_weights,
    load_superpoint_net,
    sample_descriptors,
    simple_nms,
    sliding_max,
)
from impcli.io.images import load_image
from impcli.weights import cache_dir, resolve_weights, weights_dir

DATA = Path(__file__).parent / "data"
IMAGE0 = DATA / "herzjesu_0.jpg"
IMAGE1 = DATA / "herzjesu_1.jpg"
ENV_VAR = "IMPCLI_SUPERPOINT_WEIGHTS"

# The parameter names and shapes of MagicLeap's superpoint_v1.pth, in file order.
SUPERPOINT_V1_KEYS = [
    "conv1a.weight", "conv1a.bias", "conv1b.weight", "conv1b.bias",
    "conv2a.weight", "conv2a.bias", "conv2b.weight", "conv2b.bias",
    "conv3a.weight", "conv3a.bias", "conv3b.weight", "conv3b.bias",
    "conv4a.weight", "conv4a.bias", "conv4b.weight", "conv4b.bias",
    "convPa.weight", "convPa.bias", "convPb.weight", "convPb.bias",
    "convDa.weight", "convDa.bias", "convDb.weight", "convDb.bias",
]  # fmt: skip
SUPERPOINT_V1_WEIGHT_SHAPES = {
    "conv1a": (64, 1, 3, 3), "conv1b": (64, 64, 3, 3),
    "conv2a": (64, 64, 3, 3), "conv2b": (64, 64, 3, 3),
    "conv3a": (128, 64, 3, 3), "conv3b": (128, 128, 3, 3),
    "conv4a": (128, 128, 3, 3), "conv4b": (128, 128, 3, 3),
    "convPa": (256, 128, 3, 3), "convPb": (65, 256, 1, 1),
    "convDa": (256, 128, 3, 3), "convDb": (256, 256, 1, 1),
}  # fmt: skip


def gaussian_blob(centre: tuple[float, float], size: tuple[int, int] = (320, 240), sigma: float = 6.0) -> np.ndarray:
    w, h = size
    y, x = np.mgrid[0:h, 0:w]
    blob = np.exp(-((x - centre[0]) ** 2 + (y - centre[1]) ** 2) / (2 * sigma**2))
    return (0.2 + 0.6 * blob).astype(np.float32)


def nearest_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For each point of `a`, the distance to the nearest point of `b`."""
    return np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2).min(axis=1)


def assert_well_formed(features: Features, dim: int, limit: int, image_size: tuple[int, int]) -> None:
    n = len(features)
    assert 0 < n <= limit
    assert features.keypoints.shape == (n, 2) and features.keypoints.dtype == np.float32
    assert features.scores.shape == (n,) and features.scores.dtype == np.float32
    assert features.descriptors.shape == (n, dim) and features.descriptors.dtype == np.float32
    assert features.image_size == image_size
    assert features.scores.min() >= 0.0 and features.scores.max() <= 1.0
    assert np.all(np.diff(features.scores) <= 0), "sorted by score, best first"
    np.testing.assert_allclose(np.linalg.norm(features.descriptors, axis=1), 1.0, atol=1e-5)
    w, h = image_size
    assert features.keypoints.min() >= -0.5
    assert np.all(features.keypoints[:, 0] <= w - 0.5) and np.all(features.keypoints[:, 1] <= h - 0.5)
    assert len(np.unique(features.keypoints, axis=0)) == n, "one keypoint per location"


def assert_same(a: Features, b: Features) -> None:
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.scores, b.scores)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)


# --- RootSIFT --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def photo_sift() -> Features:
    return RootSIFT(max_keypoints=500).extract(load_image(IMAGE0))


def test_rootsift_output_is_well_formed(photo_sift: Features) -> None:
    assert_well_formed(photo_sift, 128, 500, (640, 427))
    assert len(photo_sift) == 500  # a textured photo fills the budget
    assert photo_sift.scores[0] == 1.0  # normalised by the strongest response
    assert photo_sift.descriptors.min() >= 0.0


def test_rootsift_is_deterministic(photo_sift: Features) -> None:
    assert_same(photo_sift, RootSIFT(max_keypoints=500).extract(load_image(IMAGE0)))


def test_rootsift_top_n_is_a_prefix_of_a_larger_budget(photo_sift: Features) -> None:
    fewer = RootSIFT(max_keypoints=100).extract(load_image(IMAGE0))
    np.testing.assert_array_equal(fewer.keypoints, photo_sift.keypoints[:100])


def _both_paths(extractor: RootSIFT, image) -> tuple[Features, Features]:
    """`extract` (one scale space where it can) and the two-scale-space reference path."""
    gray8 = np.clip(np.rint(image.gray * 255.0), 0, 255).astype(np.uint8)
    return extractor.extract(image), extractor._features(image, *extractor._two_pyramids(gray8))


@pytest.mark.parametrize("budget", [64, 500, 2048])
def test_rootsift_in_one_scale_space_equals_the_two_pass_path(budget: int) -> None:
    # The copy of a point kept among its orientation copies depends on their order: it must be detect's.
    image = load_image(IMAGE0, resize=None)
    fast, reference = _both_paths(RootSIFT(max_keypoints=budget), image)
    assert len(fast) == min(budget, len(reference)) and len(fast) > 0
    assert_same(fast, reference)


def test_rootsift_falls_back_when_orientation_copies_fill_the_cut(monkeypatch) -> None:
    import impcli.features.rootsift as rootsift

    monkeypatch.setattr(rootsift, "DESCRIBE_MARGIN", 1.0)  # no room for copies above the cut
    extractor, image = RootSIFT(max_keypoints=500), load_image(IMAGE0)
    gray8 = np.clip(np.rint(image.gray * 255.0), 0, 255).astype(np.uint8)
    assert extractor._one_pyramid(gray8) is None
    assert_same(*_both_paths(extractor, image))


def test_root_sift_descriptor_formula() -> None:
    sift = np.array([[4.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0], [0.0, 0.0, 0.0, 0.0], [9.0, 16.0, 0.0, 0.0]])
    root, valid = root_sift(sift)
    np.testing.assert_allclose(root[0], [1, 0, 0, 0])
    np.testing.assert_allclose(root[1], [0.5, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(root[3], np.sqrt([9 / 25, 16 / 25, 0, 0]), rtol=1e-6)
    assert valid.tolist() == [True, True, False, True]


@pytest.mark.parametrize("resize", [None, 160, 100])
def test_rootsift_locates_a_blob_in_original_pixels(resize: int | None) -> None:
    centre = (150.3, 97.8)
    features = RootSIFT().extract(load_image(gaussian_blob(centre), resize=resize))
    assert len(features) >= 1
    # No half-pixel bias, whatever the resize: the pixel-centre mapping and precise upscaling.
    np.testing.assert_allclose(features.keypoints[0], centre, atol=0.1)


def test_rootsift_keypoints_agree_across_resizes() -> None:
    full = RootSIFT(max_keypoints=None).extract(load_image(IMAGE0, resize=None))
    half = RootSIFT(max_keypoints=300).extract(load_image(IMAGE0, resize=320))
    assert half.image_size == full.image_size == (640, 427)
    close = nearest_distances(half.keypoints, full.keypoints) < 2.0
    assert close.mean() > 0.75


def test_rootsift_matches_obey_the_ground_truth_epipolar_geometry() -> None:
    # Also checks tests/data/pairs_with_gt.txt: K is for the 640 px images.
    fields = (DATA / "pairs_with_gt.txt").read_text().split()
    assert fields[:2] == ["herzjesu_0.jpg", "herzjesu_1.jpg"]
    k0, k1 = (np.array(fields[i : i + 9], float).reshape(3, 3) for i in (4, 13))
    pose = np.array(fields[22:38], float).reshape(4, 4)
    r, t = pose[:3, :3], pose[:3, 3]
    t_cross = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    fundamental = np.linalg.inv(k1).T @ t_cross @ r @ np.linalg.inv(k0)

    extractor = RootSIFT(max_keypoints=1000)
    f0 = extractor.extract(load_image(IMAGE0, resize=320))
    f1 = extractor.extract(load_image(IMAGE1, resize=320))
    similarity = f0.descriptors @ f1.descriptors.T
    best1, best0 = similarity.argmax(axis=1), similarity.argmax(axis=0)
    mutual = np.flatnonzero(best0[best1] == np.arange(len(best1)))
    assert len(mutual) > 100
    p0 = np.c_[f0.keypoints[mutual], np.ones(len(mutual))]
    p1 = np.c_[f1.keypoints[best1[mutual]], np.ones(len(mutual))]
    lines = p0 @ fundamental.T
    distance = np.abs((lines * p1).sum(axis=1)) / np.hypot(lines[:, 0], lines[:, 1])
    assert np.median(distance) < 1.0  # original pixels, though extracted at half size
    assert (distance < 2.0).mean() > 0.6


@pytest.mark.parametrize(
    "image",
    [np.full((120, 160), 0.5, np.float32), np.random.default_rng(3).random((8, 8)), np.zeros((2, 2))],
    ids=["flat-grey", "8x8", "2x2"],
)
def test_rootsift_without_texture_gives_no_keypoints(image: np.ndarray) -> None:
    loaded = load_image(image)
    features = RootSIFT().extract(loaded)
    assert len(features) == 0
    assert features.keypoints.shape == (0, 2) and features.descriptors.shape == (0, 128)
    assert features.image_size == loaded.original_size


@pytest.mark.parametrize("limit", [0, -3, 2.5, True])
def test_bad_keypoint_budgets_raise(limit: object) -> None:
    with pytest.raises(ImpError, match="max_keypoints"):
        RootSIFT(max_keypoints=limit)  # type: ignore[arg-type]


# --- SuperPoint ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def random_net() -> SuperPointNet:
    torch.manual_seed(0)
    return SuperPointNet().eval()


@pytest.fixture()
def weights_file(tmp_path: Path, random_net: SuperPointNet) -> Path:
    path = tmp_path / "superpoint_v1.pth"
    torch.save(random_net.state_dict(), path)
    return path


@pytest.fixture()
def no_weights_anywhere(tmp_path: Path, monkeypatch) -> tuple[Path, Path]:
    """Point every default location at empty temporary folders."""
    repo_weights, cache = tmp_path / "repo" / "weights", tmp_path / "xdg"
    monkeypatch.setattr(impcli.weights, "weights_dir", lambda: repo_weights)
    monkeypatch.setenv("XDG_CACHE_HOME", str(cache))
    monkeypatch.delenv(ENV_VAR, raising=False)
    return repo_weights, cache / "impcli"


@pytest.fixture(scope="module")
def small_photo():
    return load_image(IMAGE0, resize=320)


def test_superpoint_state_dict_has_the_superpoint_v1_layout(random_net: SuperPointNet) -> None:
    state = random_net.state_dict()
    assert list(state) == SUPERPOINT_V1_KEYS
    for layer, shape in SUPERPOINT_V1_WEIGHT_SHAPES.items():
        assert tuple(state[f"{layer}.weight"].shape) == shape
        assert tuple(state[f"{layer}.bias"].shape) == (shape[0],)


def test_superpoint_output_is_well_formed(random_net: SuperPointNet, small_photo) -> None:
    features = SuperPoint(random_net, max_keypoints=300).extract(small_photo)
    assert_well_formed(features, 256, 300, (640, 427))
    assert len(features) == 300
    # Border removal: 4 resized pixels (x2 in original pixels) from the network's crop.
    resized = (features.keypoints + 0.5) / np.array(small_photo.scale, np.float32) - 0.5
    w8, h8 = (small_photo.size[0] // 8) * 8, (small_photo.size[1] // 8) * 8
    assert resized.min() >= 4 - 1e-3
    assert np.all(resized[:, 0] <= w8 - 5 + 1e-3) and np.all(resized[:, 1] <= h8 - 5 + 1e-3)


def test_superpoint_weights_load_through_explicit_path_and_env_var(
    random_net: SuperPointNet, weights_file: Path, small_photo, monkeypatch
) -> None:
    reference = SuperPoint(random_net, max_keypoints=200).extract(small_photo)
    explicit = SuperPoint.from_weights(str(weights_file), max_keypoints=200).extract(small_photo)
    assert_same(reference, explicit)
    monkeypatch.setenv(ENV_VAR, str(weights_file))
    assert find_superpoint_weights(None) == weights_file.resolve()
    from_env = get_extractor("superpoint", max_keypoints=200).extract(small_photo)
    assert_same(reference, from_env)


def test_superpoint_small_image_gives_no_keypoints(random_net: SuperPointNet) -> None:
    extractor = SuperPoint(random_net)
    for size in [(8, 8), (7, 30)]:
        features = extractor.extract(load_image(np.random.default_rng(4).random(size)))
        assert len(features) == 0 and features.descriptors.shape == (0, 256)


def test_corrupt_weights_raise(tmp_path: Path) -> None:
    path = tmp_path / "superpoint_v1.pth"
    path.write_bytes(b"definitely not a torch file")
    with pytest.raises(ImpError, match="cannot read SuperPoint weights"):
        load_superpoint_net(path)


def test_weights_with_wrong_keys_raise(tmp_path: Path, random_net: SuperPointNet) -> None:
    path = tmp_path / "wrapped.pth"
    torch.save({f"module.{k}": v for k, v in random_net.state_dict().items()}, path)
    with pytest.raises(ImpError, match="not a superpoint_v1.pth state dict"):
        load_superpoint_net(path)
    partial = dict(random_net.state_dict())
    del partial["convDb.bias"]
    torch.save(partial, path)
    with pytest.raises(ImpError, match="missing convDb.bias"):
        load_superpoint_net(path)


def test_weights_with_wrong_shapes_raise(tmp_path: Path, random_net: SuperPointNet) -> None:
    state = dict(random_net.state_dict())
    state["convDb.weight"] = torch.zeros(128, 256, 1, 1)
    path = tmp_path / "narrow.pth"
    torch.save(state, path)
    with pytest.raises(ImpError, match="convDb.weight has shape"):
        load_superpoint_net(path)


def test_missing_superpoint_weights_name_every_place(no_weights_anywhere: tuple[Path, Path]) -> None:
    repo_weights, cache = no_weights_anywhere
    for attempt in (lambda: find_superpoint_weights(None), lambda: get_extractor("superpoint")):
        with pytest.raises(ImpError) as info:
            attempt()
        message = str(info.value)
        assert "\n" not in message
        assert str(repo_weights / "superpoint_v1.pth") in message
        assert str(cache / "superpoint_v1.pth") in message
        assert ENV_VAR in message
        assert "explicit" in message
        assert "not shipped" in message and "licence" in message


def test_named_weights_that_do_not_exist_raise(tmp_path: Path, monkeypatch) -> None:
    with pytest.raises(ImpError, match="given explicitly"):
        find_superpoint_weights(str(tmp_path / "missing.pth"))
    monkeypatch.setenv(ENV_VAR, str(tmp_path / "missing.pth"))
    with pytest.raises(ImpError, match=ENV_VAR):
        find_superpoint_weights(None)


def test_superpoint_on_unavailable_or_invalid_device(random_net: SuperPointNet) -> None:
    with pytest.raises(ImpError, match="invalid torch device"):
        SuperPoint(random_net, device="banana")
    if not torch.cuda.is_available():
        with pytest.raises(ImpError, match="CUDA is not available"):
            SuperPoint(random_net, device="cuda")


def test_nms_keeps_window_maxima_and_recovers_chains() -> None:
    scores = torch.zeros(1, 20, 20)
    scores[0, 10, 2] = 0.9  # strongest
    scores[0, 10, 6] = 0.8  # within 4 px of it: suppressed
    scores[0, 10, 10] = 0.7  # only near the suppressed one: kept
    scores[0, 3, 15] = 0.5  # isolated
    kept = torch.nonzero(simple_nms(scores, 4)[0]).tolist()
    assert kept == [[3, 15], [10, 2], [10, 10]]


@pytest.mark.parametrize("radius", [1, 2, 3, 4, 8])
def test_sliding_maxima_are_the_max_pool_windows(radius: int) -> None:
    generator = torch.Generator().manual_seed(radius)
    scores = torch.rand(2, 23, 31, generator=generator)
    scores[0, 5:9, 5:9] = 0.5  # ties
    binary = (scores > 0.8).float()  # as simple_nms pools its masks
    for x in (scores, binary, -scores):
        size = 2 * radius + 1
        expected = torch.nn.functional.max_pool2d(x, (1, size), stride=1, padding=(0, radius))
        assert torch.equal(sliding_max(x, radius, dim=-1), expected)
        expected = torch.nn.functional.max_pool2d(x, (size, 1), stride=1, padding=(radius, 0))
        assert torch.equal(sliding_max(x, radius, dim=-2), expected)
        assert torch.equal(sliding_max(x, radius, dim=1), expected)


def test_descriptor_sampling_uses_cell_centres() -> None:
    dense = torch.randn(1, 4, 3, 5)
    # Cell (row 1, column 2) is centred on pixel (8*2 + 3.5, 8*1 + 3.5).
    at_centre = sample_descriptors(dense, torch.tensor([[19.5, 11.5]]))
    expected = torch.nn.functional.normalize(dense[0, :, 1, 2], dim=0)
    torch.testing.assert_close(at_centre[0], expected)
    halfway = sample_descriptors(dense, torch.tensor([[23.5, 11.5]]))
    mean = torch.nn.functional.normalize(dense[0, :, 1, 2] + dense[0, :, 1, 3], dim=0)
    torch.testing.assert_close(halfway[0], mean)


# --- weight lookup ---------------------------------------------------------------------------


def test_weights_dir_is_the_repository_folder() -> None:
    assert weights_dir() == Path(__file__).resolve().parents[1] / "weights"


def test_cache_dir_follows_xdg(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "impcli"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/ignored")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "impcli"


def test_lookup_order(tmp_path: Path, no_weights_anywhere: tuple[Path, Path], monkeypatch) -> None:
    repo_weights, cache = no_weights_anywhere
    places = {"explicit": tmp_path / "mine", "env": tmp_path / "env", "repo": repo_weights, "cache": cache}
    for folder in places.values():
        folder.mkdir(parents=True)
        (folder / "w.bin").write_bytes(b"x")
    monkeypatch.setenv("W_PATH", str(places["env"] / "w.bin"))

    def found() -> Path:
        return resolve_weights("w.bin", explicit=explicit, env_var="W_PATH")

    explicit: str | None = str(places["explicit"])  # a folder holding the file is accepted
    assert found() == (places["explicit"] / "w.bin").resolve()
    explicit = None
    assert found() == (places["env"] / "w.bin").resolve()
    monkeypatch.delenv("W_PATH")
    assert found() == (repo_weights / "w.bin").resolve()
    (repo_weights / "w.bin").unlink()
    assert found() == (cache / "w.bin").resolve()
    (cache / "w.bin").unlink()
    with pytest.raises(ImpError, match="w.bin not found"):
        found()


# --- registry --------------------------------------------------------------------------------


def test_registry_lists_and_builds_extractors() -> None:
    assert set(EXTRACTORS) == {"rootsift", "superpoint", "aliked"}
    extractor = get_extractor("RootSIFT", max_keypoints=10)
    assert isinstance(extractor, RootSIFT)
    assert extractor.name == "rootsift" and extractor.descriptor_dim == 128
    assert extractor.max_keypoints == 10


def test_registry_builds_superpoint_from_weights(weights_file: Path) -> None:
    extractor = get_extractor("superpoint", max_keypoints=50, weights=str(weights_file))
    assert isinstance(extractor, SuperPoint)
    assert extractor.name == "superpoint" and extractor.descriptor_dim == 256
    assert extractor.max_keypoints == 50
    assert extractor.detection_threshold == 0.005  # the published value unless asked
    assert get_extractor("superpoint", weights=str(weights_file), detection_threshold=0.02).detection_threshold == 0.02


def test_unknown_extractor_lists_the_known_ones() -> None:
    with pytest.raises(ImpError, match="unknown feature type 'orb'.*rootsift, superpoint"):
        get_extractor("orb")


def test_rootsift_does_not_import_torch() -> None:
    code = (
        "import sys, numpy as np; from impcli.features import get_extractor; "
        "from impcli.io.images import load_image; "
        "get_extractor('rootsift').extract(load_image(np.zeros((16, 16)))); "
        "assert 'torch' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
