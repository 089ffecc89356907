"""Build hook: bundle the shipped weights and the example pair into the package.

The sources stay where a reader of the repository looks for them, `weights/` and `examples/` at
the top; a wheel (and `pip install .`) gets copies in `impcli/weights/` and `impcli/examples/`,
which is where `impcli.weights.weights_dir()` looks outside a checkout. An editable install
copies nothing: it finds the top-level folders of its checkout.
"""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent

#: (source file in the repository, folder inside the package)
BUNDLED = [
    ("weights/imp_rootsift.pt", "weights"),
    ("weights/imp_aliked.pt", "weights"),
    ("weights/aliked-n16.pth", "weights"),
    ("weights/LICENSE_ALIKED", "weights"),
    ("weights/lightglue_aliked.pt", "weights"),
    ("weights/LICENSE_LIGHTGLUE", "weights"),
    ("weights/NOTICE_LIGHTGLUE", "weights"),
    ("weights/MODEL_CARD_ALIKED.md", "weights"),
    ("weights/README.md", "weights"),
    ("weights/MODEL_CARD.md", "weights"),
    ("examples/herzjesu_0.jpg", "examples"),
    ("examples/herzjesu_1.jpg", "examples"),
    ("examples/K.txt", "examples"),
    ("examples/pairs_with_gt.txt", "examples"),
    ("examples/README.md", "examples"),
]


class BuildWithBundledFiles(build_py):
    """build_py, then the files of BUNDLED copied into the built package."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return
        for source, folder in BUNDLED:
            target = Path(self.build_lib) / "impcli" / folder
            self.mkpath(str(target))
            self.copy_file(str(ROOT / source), str(target / Path(source).name))


setup(cmdclass={"build_py": BuildWithBundledFiles})
