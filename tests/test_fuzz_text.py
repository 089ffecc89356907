"""Fuzzing the readers of text a user writes: pairs files, image names, intrinsics (option
values and files), cameras files (`imp reconstruct --cameras`, a scene's cameras.txt) and
`imp viz --gt` files.

Each either returns a correct result (checked here) or raises one ImpError line.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from hypothesis import example, given
from hypothesis import strategies as st

from fuzzing import budget, result_or_imp_error
from impcli.batch.pairs import image_path
from impcli.cli.common import parse_intrinsics
from impcli.cli.viz import ground_truth_pose
from impcli.datasets.scenes import read_cameras
from impcli.geometry.pose import intrinsics_from_string
from impcli.io.pairs import GT_COLUMNS, HOMOGRAPHY_COLUMNS, read_pairs
from impcli.reconstruction.cameras import read_intrinsics_file

#: Whitespace Python's split() knows, and characters that look like it but are not.
ODD_SPACES = [" ", "\t", "\u00a0", "\u2003", "\u3000", "\x0b", "\x0c", "\r", "\x85", "\u2028", "\u200b", "\ufeff"]
ENCODINGS = ["utf-8", "utf-8-sig", "utf-16", "latin-1", "cp1252"]

NUMBER_TEXT = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=False).map(repr),
    st.integers(-10**6, 10**6).map(str),
    st.sampled_from(["0", "1", "-1", "1e308", "1e-308", "nan", "inf", "-inf", "1,5", "0x10", "1_000", "", "--1"]),
)
NAME = st.text(st.characters(blacklist_categories=["Cs"]), min_size=1, max_size=12).filter(lambda s: s.split() == [s])


def valid_K(K: np.ndarray) -> bool:
    return (K.shape == (3, 3) and np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0
            and np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0)


@st.composite
def pair_lines(draw) -> str:
    """A line of a pairs file: two names, then 0, 9, 36 or a random number of number-like fields."""
    names = [draw(NAME), draw(NAME)]
    count = draw(st.sampled_from([0, HOMOGRAPHY_COLUMNS - 2, GT_COLUMNS - 2, draw(st.integers(0, 40))]))
    if count == GT_COLUMNS - 2 and draw(st.booleans()):
        # A plausible pose line, so that the valid path is reached too.
        K = ["500", "0", "320", "0", "500", "240", "0", "0", "1"]
        numbers = ["0", "0"] + K + K + [str(v) for v in np.eye(4).ravel()]
        numbers = [draw(NUMBER_TEXT) if draw(st.integers(0, 9)) == 0 else v for v in numbers]
    else:
        numbers = [draw(NUMBER_TEXT) for _ in range(count)]
    space = draw(st.sampled_from(ODD_SPACES))
    comment = draw(st.sampled_from(["", " # a comment", "#", " #x y"]))
    return space.join(names + numbers) + comment


@budget(ci=80, long=8_000)
@given(lines=st.lists(st.one_of(pair_lines(), st.text(max_size=60)), max_size=6),
       newline=st.sampled_from(["\n", "\r\n", "\r"]), encoding=st.sampled_from(ENCODINGS))
@example(lines=["a.jpg b.jpg"], newline="\n", encoding="utf-8-sig")
@example(lines=["a\x00.jpg b.jpg"], newline="\n", encoding="utf-8")
def test_pairs_files_are_refused_or_parsed(tmp_path_factory, lines, newline, encoding):
    path = tmp_path_factory.mktemp("pairs") / "pairs.txt"
    try:
        path.write_bytes(newline.join(lines).encode(encoding))
    except UnicodeEncodeError:
        return
    entries, error = result_or_imp_error(lambda: read_pairs(path))
    if error is not None:
        return
    for entry in entries:
        assert entry.name0 and entry.name1 and not entry.name0.startswith("\ufeff")
        assert "\x00" not in entry.name0 + entry.name1
        for K in (entry.K0, entry.K1):
            assert K is None or valid_K(K)
        if entry.T_0to1 is not None:
            R = entry.T_0to1[:3, :3]
            assert np.allclose(R.T @ R, np.eye(3), atol=1e-3) and np.all(np.isfinite(entry.T_0to1))
        if entry.H is not None:
            assert entry.H.shape == (3, 3) and np.all(np.isfinite(entry.H))


def test_a_pairs_file_with_a_byte_order_mark_reads_its_first_name(tmp_path):
    """Windows editors start UTF-8 files with U+FEFF; it is not part of the first image's name."""
    path = tmp_path / "pairs.txt"
    path.write_bytes("a.jpg b.jpg\n".encode("utf-8-sig"))
    assert read_pairs(path)[0].names == ("a.jpg", "b.jpg")


@budget(ci=100, long=10_000)
@given(parts=st.lists(st.one_of(st.sampled_from(["..", ".", "", "~", "/", "\\", "C:", "\x00", "sub", "link"]), NAME),
                      min_size=1, max_size=6),
       sep=st.sampled_from(["/", "\\"]))
@example(parts=["a\x00b.jpg"], sep="/")
@example(parts=["link", "..", "x"], sep="/")
def test_image_names_stay_inside_the_image_folder(tmp_path_factory, parts, sep):
    root = tmp_path_factory.mktemp("names")
    images = root / "images"
    (images / "sub").mkdir(parents=True)
    (root / "secret.jpg").write_bytes(b"x")
    (images / "link").symlink_to(root)
    name = sep.join(parts)
    path, error = result_or_imp_error(lambda: image_path(images, name))
    if error is None:
        assert path.resolve().is_relative_to(images.resolve()), f"{name!r} escapes to {path.resolve()}"


INTRINSIC_TEXT = st.one_of(
    st.text(max_size=40),
    st.lists(NUMBER_TEXT, max_size=10).flatmap(lambda xs: st.sampled_from([",", " ", ", ", "\t"]).map(lambda s: s.join(xs))),
    st.sampled_from(["~", "~nosuchuser/K.txt", "~nosuchuser", "nan,nan,1,1", "500,500,320,240", "1e400,1,1,1"]),
)


@budget(ci=100, long=15_000)
@given(value=INTRINSIC_TEXT)
@example(value="~nosuchuser")
@example(value="500,500,320,240")
@example(value="1000000000,0,0,0,1,0,0,1,1")  # K[2, 1] = 1 passed a tolerance scaled by fx
@example(value="100,0,0,0,1,0,0,0,1E-307")  # dividing by K[2, 2] overflowed to inf
@example(value=":\n")  # quoted in the error, the line break made it two lines
def test_intrinsics_option_values_are_refused_or_parsed(value):
    K, error = result_or_imp_error(lambda: parse_intrinsics(value, "--K0"))
    if error is None:
        assert valid_K(K)
    K, error = result_or_imp_error(lambda: intrinsics_from_string(value))
    if error is None:
        assert valid_K(K)


@budget(ci=60, long=6_000)
@given(text=st.one_of(INTRINSIC_TEXT, st.lists(st.lists(NUMBER_TEXT, max_size=4).map(" ".join), max_size=4).map("\n".join)),
       encoding=st.sampled_from(ENCODINGS), raw=st.one_of(st.none(), st.binary(max_size=64)))
@example(text="", encoding="utf-8", raw=b"\xff\xfe5\x00")
def test_intrinsics_files_are_refused_or_parsed(tmp_path_factory, text, encoding, raw):
    path = tmp_path_factory.mktemp("K") / "K.txt"
    try:
        path.write_bytes(raw if raw is not None else text.encode(encoding))
    except UnicodeEncodeError:
        return
    K, error = result_or_imp_error(lambda: parse_intrinsics(str(path), "--K0"))
    if error is None:
        assert valid_K(K)


@st.composite
def camera_lines(draw, numbers: int) -> str:
    fields = [draw(NAME)] + [draw(NUMBER_TEXT) for _ in range(draw(st.sampled_from([numbers, draw(st.integers(0, 20))])))]
    return draw(st.sampled_from(ODD_SPACES[:3])).join(fields)


def _write_text(path: Path, lines: list[str], encoding: str, raw: bytes | None) -> bool:
    try:
        path.write_bytes(raw if raw is not None else "\n".join(lines).encode(encoding))
    except UnicodeEncodeError:
        return False
    return True


@budget(ci=60, long=6_000)
@given(lines=st.lists(st.one_of(camera_lines(4), st.text(max_size=30)), max_size=5),
       encoding=st.sampled_from(ENCODINGS), raw=st.one_of(st.none(), st.binary(max_size=64)))
@example(lines=[], encoding="utf-8", raw=b"a.jpg 1 1 1 1\n\xff\xfe")
@example(lines=["a.jpg nan 1 1 1"], encoding="utf-8", raw=None)
def test_cameras_files_are_refused_or_parsed(tmp_path_factory, lines, encoding, raw):
    """`imp reconstruct --cameras FILE`: name fx fy cx cy per line."""
    path = tmp_path_factory.mktemp("cams") / "cameras.txt"
    if not _write_text(path, lines, encoding, raw):
        return
    cameras, error = result_or_imp_error(lambda: read_intrinsics_file(path))
    if error is None:
        assert all(valid_K(K) for K in cameras.values())


@budget(ci=60, long=6_000)
@given(lines=st.lists(st.one_of(camera_lines(16), st.text(max_size=30)), max_size=5),
       encoding=st.sampled_from(ENCODINGS), raw=st.one_of(st.none(), st.binary(max_size=64)))
@example(lines=["a.jpg 500 500 320 240 1 0 0 0 1 0 0 0 1 0 0 nan"], encoding="utf-8", raw=None)
@example(lines=["a.jpg 500 500 320 240 2 0 0 0 1 0 0 0 1 0 0 0"], encoding="utf-8", raw=None)
@example(lines=[], encoding="utf-8", raw=b"\xff\xfe")
def test_scene_cameras_files_are_refused_or_parsed(tmp_path_factory, lines, encoding, raw):
    """A training scene's cameras.txt: name fx fy cx cy R[9] t[3] per line."""
    path = tmp_path_factory.mktemp("scene") / "cameras.txt"
    if not _write_text(path, lines, encoding, raw):
        return
    cameras, error = result_or_imp_error(lambda: read_cameras(path))
    if error is None:
        for K, R, t in cameras.values():
            assert valid_K(K)
            assert np.allclose(R.T @ R, np.eye(3), atol=1e-3) and np.linalg.det(R) > 0
            assert t.shape == (3,) and np.all(np.isfinite(t))


@budget(ci=60, long=6_000)
@given(text=st.one_of(st.text(max_size=80), st.lists(NUMBER_TEXT, min_size=16, max_size=16).map(" ".join)),
       raw=st.one_of(st.none(), st.binary(max_size=64)))
@example(text="", raw=b"\xff\xfe\x00")
@example(text=" ".join(["nan"] * 16), raw=None)
@example(text=" ".join(["2"] * 16), raw=None)
def test_viz_ground_truth_files_are_refused_or_read(tmp_path_factory, text, raw):
    """`imp viz --gt FILE`: a 4x4 T_0to1, or a pairs_with_gt file."""
    path = tmp_path_factory.mktemp("gt") / "gt.txt"
    path.write_bytes(raw if raw is not None else text.encode("utf-8"))
    T, error = result_or_imp_error(lambda: ground_truth_pose(str(path), ("a.jpg", "b.jpg")))
    if error is None:
        R = T[:3, :3]
        assert T.shape == (4, 4) and np.all(np.isfinite(T)) and np.allclose(R.T @ R, np.eye(3), atol=1e-3)
