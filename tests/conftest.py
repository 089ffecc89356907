"""Shared fixtures. CLI tests use a small, seeded, randomly initialised IMP network saved like
real weights: fast, and independent of the shipped weights."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

DATA = Path(__file__).parent / "data"

#: Options that keep one CLI match to about a second on a CPU.
FAST_OPTIONS = ["--max-keypoints", "256", "--resize", "320", "--threads", "1"]


def load_tool(name: str):
    """tools/<name>.py as a module (the tools are scripts, not part of the package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, Path(__file__).parents[1] / "tools" / f"{name}.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    return tool


@pytest.fixture(scope="session")
def random_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """imp_rootsift.pt holding a seeded random 3-block IMP network."""
    import torch

    from impcli.models.imp import IMP, IMPConfig, save_model

    path = tmp_path_factory.mktemp("weights") / "imp_rootsift.pt"
    torch.manual_seed(0)
    save_model(IMP(IMPConfig(num_blocks=3)), path)
    return path


@pytest.fixture()
def weights_env(random_weights: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """$IMPCLI_MATCHER_WEIGHTS pointing at the random weights (for commands run without --weights)."""
    monkeypatch.setenv("IMPCLI_MATCHER_WEIGHTS", str(random_weights))
    return random_weights


@pytest.fixture(scope="session")
def herzjesu() -> tuple[Path, Path]:
    """Two 640x427 views of the Herz-Jesu facade (Strecha), with pairs_with_gt.txt beside them."""
    return DATA / "herzjesu_0.jpg", DATA / "herzjesu_1.jpg"


@pytest.fixture(scope="session")
def texture_dir(tmp_path_factory) -> Path:
    """A few textured photographs drawn here, so the tests need no data folder."""
    folder = tmp_path_factory.mktemp("textures")
    rng = np.random.default_rng(7)
    for k in range(5):
        h, w = 240, 320
        img = cv2.resize(rng.uniform(0, 255, (12, 16, 3)), (w, h), interpolation=cv2.INTER_CUBIC)
        for _ in range(60):
            colour = [int(c) for c in rng.integers(0, 256, 3)]
            centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            if rng.random() < 0.5:
                cv2.circle(img, centre, int(rng.integers(3, 25)), colour, -1)
            else:
                cv2.rectangle(img, centre, (centre[0] + int(rng.integers(4, 40)), centre[1] + int(rng.integers(4, 40))), colour, -1)
        img = cv2.GaussianBlur(np.clip(img, 0, 255).astype(np.uint8), (0, 0), 0.8)
        cv2.imwrite(str(folder / f"tex{k}.jpg"), img)
    return folder
