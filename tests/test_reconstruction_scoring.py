"""Scores of reconstructions against ground truth, on poses whose errors are known by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from impcli.reconstruction.scoring import (
    CameraPose,
    camera_centre_errors,
    mean_average_accuracy,
    relative_pose_auc,
    relative_pose_errors,
    score_reconstruction,
    umeyama,
)


def rotation_z(degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])


def rotation_x(degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    return np.array([[1.0, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def pose_at(centre, R=np.eye(3)) -> CameraPose:
    """A camera at `centre` (world) with rotation R: t = -R C."""
    R = np.asarray(R, float)
    return CameraPose(R, -R @ np.asarray(centre, float))


TRUTH = {
    "a.jpg": pose_at([0, 0, 0]),
    "b.jpg": pose_at([1, 0, 0], rotation_z(10)),
    "c.jpg": pose_at([0, 1, 0], rotation_x(-5)),
    "d.jpg": pose_at([1, 1, 0.5], rotation_z(-20)),
}


def similar(poses: dict[str, CameraPose], s: float, R: np.ndarray, t: np.ndarray) -> dict[str, CameraPose]:
    """The same cameras in a world moved by X' = s R X + t (the gauge SfM cannot fix)."""
    out = {}
    for name, p in poses.items():
        # X_cam = R_i X + t_i = R_i R^T (X' - t) / s + t_i; scale the camera frame by s.
        R_new = p.R @ R.T
        out[name] = CameraPose(R_new, s * p.t - R_new @ t)
    return out


def test_centre_is_minus_R_transpose_t():
    pose = pose_at([1.0, 2.0, 3.0], rotation_z(30))
    np.testing.assert_allclose(pose.centre, [1, 2, 3], atol=1e-12)


def test_a_similar_copy_of_the_truth_has_no_error():
    moved = similar(TRUTH, 2.5, rotation_x(40) @ rotation_z(15), np.array([3.0, -1.0, 7.0]))
    errors = relative_pose_errors(moved, TRUTH)
    assert len(errors) == 6  # every pair of four images
    assert max(errors.values()) < 1e-6
    assert max(camera_centre_errors(moved, TRUTH).values()) < 1e-9
    score = score_reconstruction(moved, TRUTH)
    assert score.registered == 4 and score.auc == pytest.approx((1.0, 1.0, 1.0), abs=1e-5) and score.maa == 1.0


def test_a_camera_turned_by_3_degrees_errs_by_3_on_its_pairs():
    estimate = dict(TRUTH)
    b = TRUTH["b.jpg"]
    # Turn camera b about its own centre: R' = Rz(3) R, same centre.
    R = rotation_z(3) @ b.R
    estimate["b.jpg"] = CameraPose(R, -R @ b.centre)
    errors = relative_pose_errors(estimate, TRUTH)
    for (n0, n1), err in errors.items():
        if "b.jpg" in (n0, n1):
            # The rotation error is exactly 3; the direction error to the others is at most that.
            assert err == pytest.approx(3.0, abs=1e-9)
        else:
            assert err < 1e-9


def test_an_unregistered_image_makes_its_pairs_infinite():
    estimate = {k: v for k, v in TRUTH.items() if k != "d.jpg"}
    errors = relative_pose_errors(estimate, TRUTH)
    assert sorted(k for k, v in errors.items() if math.isinf(v)) == [("a.jpg", "d.jpg"), ("b.jpg", "d.jpg"), ("c.jpg", "d.jpg")]
    score = score_reconstruction(estimate, TRUTH)
    assert score.registered == 3 and score.images == 4
    # Half the pairs are exact, half infinite: the AUC is 0.5 at every threshold.
    assert score.auc == pytest.approx((0.5, 0.5, 0.5), abs=1e-6)


def test_auc_by_hand():
    # One pair at 0.5 deg of three: recall 1/3 from 0.5 deg. Area to 1 deg:
    # the ramp 0.5 * 0.5 * 1/3 plus the flat 0.5 * 1/3 = 1/4, over 1 -> 0.25.
    assert relative_pose_auc([0.5, math.inf, math.inf], [1.0]) == pytest.approx([0.25])


def test_mean_average_accuracy_by_hand():
    # Below t: 1/3 for t = 1, 2, 3; 2/3 for t = 4..10 -> (3 * 1/3 + 7 * 2/3) / 10 = 17/30.
    assert mean_average_accuracy([0.5, 3.5, math.inf]) == pytest.approx(17 / 30)
    assert mean_average_accuracy([math.nan]) == 0.0
    assert mean_average_accuracy([]) == 0.0


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    source = rng.normal(size=(10, 3))
    R = rotation_x(25) @ rotation_z(-70)
    target = 0.3 * source @ R.T + np.array([1.0, 2.0, -3.0])
    sim = umeyama(source, target)
    assert sim.scale == pytest.approx(0.3)
    np.testing.assert_allclose(sim.R, R, atol=1e-10)
    np.testing.assert_allclose(sim.apply(source), target, atol=1e-10)


def test_umeyama_never_returns_a_reflection():
    rng = np.random.default_rng(1)
    source = rng.normal(size=(8, 3))
    mirrored = source * np.array([1.0, 1.0, -1.0])
    sim = umeyama(source, mirrored)
    assert np.linalg.det(sim.R) == pytest.approx(1.0)


def test_umeyama_refuses_collinear_points():
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="collinear"):
        umeyama(line, line)
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(line[:2], line[:2])


def test_centre_error_after_alignment():
    estimate = similar(TRUTH, 4.0, rotation_z(90), np.array([0.0, 5.0, 0.0]))
    # Shift one estimated camera along its own optical axis by 0.4 estimate units = 0.1 truth units.
    c = estimate["c.jpg"]
    moved = c.centre + 0.4 * c.R[2]
    estimate["c.jpg"] = CameraPose(c.R, -c.R @ moved)
    errors = camera_centre_errors(estimate, TRUTH)
    # The alignment spreads the error over all four cameras, but c keeps the most of it, and
    # (least squares) the residuals are no larger than under the true similarity: 0.1^2.
    assert max(errors, key=errors.get) == "c.jpg"
    assert 0.0 < sum(e**2 for e in errors.values()) <= 0.1**2 + 1e-12
    assert camera_centre_errors({"a.jpg": TRUTH["a.jpg"]}, TRUTH) == {}


def test_nothing_registered():
    score = score_reconstruction({}, TRUTH)
    assert score.registered == 0 and score.auc == (0.0, 0.0, 0.0) and math.isinf(score.median_centre_error)
    assert score.to_dict()["median_centre_error"] is None
