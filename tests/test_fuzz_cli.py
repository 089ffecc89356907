"""The same property seen from the command line, for a handful of examples: `imp match` on a
damaged image, `imp batch` on a random pairs file or with damaged stores in OUTDIR. Exit
status 0 (or 2, some pairs failed, for batch), or 1 with one line of output; no traceback,
and no temporary file of ours left behind.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from click.testing import CliRunner
from hypothesis import example, given
from hypothesis import strategies as st
from PIL import Image

from conftest import FAST_OPTIONS
from fuzzing import budget
from test_fuzz_images import images
from test_fuzz_text import pair_lines
from impcli.cli.main import cli


def invoke(args: list[str]):
    run = CliRunner().invoke(cli, [str(a) for a in args])
    assert run.exception is None or isinstance(run.exception, SystemExit), repr(run.exception)
    return run


def one_line_or_success(run, ok=(0,)) -> None:
    if run.exit_code in ok:
        return
    lines = run.output.strip().splitlines()
    assert run.exit_code == 1 and len(lines) == 1 and lines[0].startswith("Error: "), run.output


def no_temporary_files(folder: Path) -> None:
    left = [p.name for p in folder.rglob("*") if p.name.endswith(".tmp") or ".tmp" in p.suffixes]
    assert not left, f"left behind: {left}"


@budget(ci=6, long=100)
@given(image=images(), cut=st.floats(0.05, 1.0, allow_subnormal=False))
def test_imp_match_on_a_damaged_image_is_one_line(tmp_path_factory, weights_env, herzjesu, image, cut):
    folder = tmp_path_factory.mktemp("match")
    data = image[0]
    bad = folder / "bad.png"
    bad.write_bytes(data[: max(1, int(len(data) * cut))])
    out = folder / "res.json"
    run = invoke(["match", bad, herzjesu[1], "--out", out, "-q", *FAST_OPTIONS])
    one_line_or_success(run)
    assert out.is_file() == (run.exit_code == 0)
    no_temporary_files(folder)


@budget(ci=6, long=200)
@given(lines=st.lists(st.one_of(pair_lines(), st.text(max_size=40)), max_size=4), raw=st.one_of(st.none(), st.binary(max_size=64)))
@example(lines=[], raw=b"\xff\xfe\x00a")
@example(lines=["../x.jpg y.jpg"], raw=None)
def test_imp_batch_on_a_random_pairs_file_is_one_line(tmp_path_factory, weights_env, lines, raw):
    folder = tmp_path_factory.mktemp("batch")
    (folder / "images").mkdir()
    pairs = folder / "pairs.txt"
    pairs.write_bytes(raw if raw is not None else "\n".join(lines).encode("utf-8"))
    run = invoke(["batch", pairs, "--images", folder / "images", "--out", folder / "out", "-q", *FAST_OPTIONS])
    one_line_or_success(run, ok=(0, 2))
    no_temporary_files(folder)


@budget(ci=4, long=60)
@given(which=st.sampled_from(["features.h5", "matches.h5", "failures.txt"]), noise=st.binary(max_size=300))
def test_imp_batch_with_damaged_files_in_its_folder_is_one_line(tmp_path_factory, weights_env, which, noise):
    folder = tmp_path_factory.mktemp("damaged")
    images = folder / "images"
    images.mkdir()
    rng = np.random.default_rng(0)
    for name in ("a.png", "b.png"):
        Image.fromarray(rng.integers(0, 256, (40, 48), dtype=np.uint8)).save(images / name)
    pairs = folder / "pairs.txt"
    pairs.write_text("a.png b.png\n")
    out = folder / "out"
    out.mkdir()
    (out / which).write_bytes(noise)
    run = invoke(["batch", pairs, "--images", images, "--out", out, "-q", *FAST_OPTIONS])
    one_line_or_success(run, ok=(0, 2))
    no_temporary_files(folder)


def test_pillow_warnings_about_a_damaged_file_do_not_bury_the_error_line(tmp_path, random_weights, herzjesu):
    """A TIFF cut after its header made Pillow print "Corrupt EXIF data" (two lines of warning)
    before the one error line; a real process, since pytest would capture the warning."""
    import io
    import os
    import subprocess
    import sys

    buffer = io.BytesIO()
    Image.fromarray(np.zeros((30, 40, 3), np.uint8)).save(buffer, "TIFF")
    cut = tmp_path / "cut.tif"
    cut.write_bytes(buffer.getvalue()[:8])
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=str(Path(__file__).parents[1] / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    run = subprocess.run([sys.executable, "-m", "impcli", "match", str(cut), str(herzjesu[0]), "--weights",
                          str(random_weights), *FAST_OPTIONS], env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 1 and run.stderr.strip().splitlines() == [run.stderr.strip()], run.stderr
    assert run.stderr.startswith("Error: unknown or corrupt image format")
