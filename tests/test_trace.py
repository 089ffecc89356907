"""The loop's typed trace and its JSON form, the loop's stages, and the network it talks to."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from impcli import Matcher
from impcli.models.imp import IMP, IMPConfig
from impcli.pipeline.iterative import select_keypoints
from impcli.pipeline.result import MatchResult
from impcli.pipeline.trace import BlockEntry, PoseGuidedEntry, entry_from_dict, trace_from_dicts

DATA = Path(__file__).parent / "data"


def test_block_entry_writes_todays_keys_and_leaves_out_what_it_did_not_fill():
    full = BlockEntry(4, 1386, 1261, matches=675, inliers=617, pose_change_deg=0.69, time_s=0.2)
    assert full.to_dict() == {"block": 4, "keypoints0": 1386, "keypoints1": 1261, "matches": 675, "inliers": 617,
                              "pose_change_deg": 0.69, "time_s": 0.2}
    assert list(full.to_dict()) == ["block", "keypoints0", "keypoints1", "matches", "inliers", "pose_change_deg",
                                    "time_s"]
    # A block nothing read (IMP before the first pose block) made no matches: the key is absent, not null.
    assert BlockEntry(1, 2048, 2048, time_s=0.1).to_dict() == {"block": 1, "keypoints0": 2048, "keypoints1": 2048,
                                                               "time_s": 0.1}
    # RANSAC that failed writes 0 inliers (not absent): the block did estimate.
    assert BlockEntry(3, 10, 10, matches=4, inliers=0).to_dict()["inliers"] == 0


def test_pose_guided_entry_writes_todays_keys():
    assert PoseGuidedEntry(4, 663, 0.05).to_dict() == {"stage": "pose_guided", "gated_by_block": 4, "matches": 663,
                                                       "time_s": 0.05}


@pytest.mark.parametrize("entry", [BlockEntry(2, 5, 6), BlockEntry(3, 5, 6, 4, 0, None, 0.5),
                                   BlockEntry(4, 5, 6, 4, 3, 1.25, 0.5), PoseGuidedEntry(4, 7, 0.1)])
def test_entries_read_back_as_they_were_written(entry):
    assert entry_from_dict(entry.to_dict()) == entry


def test_an_entry_no_loop_writes_is_refused():
    with pytest.raises(ValueError, match="trace entry"):
        entry_from_dict({"stage": "refinement", "matches": 3})
    with pytest.raises(KeyError):
        entry_from_dict({"block": 1, "keypoints0": 3})


def _result(trace) -> MatchResult:
    empty = np.zeros((0, 2))
    return MatchResult(empty, empty, np.zeros((0, 2), np.int64), np.zeros(0), np.zeros(0, bool), (4, 4), (4, 4),
                       iterations=trace)


def test_blocks_run_counts_blocks_not_the_pose_guided_entry():
    blocks = [BlockEntry(1, 9, 9), BlockEntry(2, 9, 9, 5), BlockEntry(3, 8, 7, 5, 4)]
    without = _result(blocks)
    with_guided = _result([*blocks, PoseGuidedEntry(3, 6)])
    assert without.blocks_run == 3 and not without.pose_guided
    assert with_guided.blocks_run == 3 and with_guided.pose_guided  # len(iterations) would say 4
    assert with_guided.blocks == blocks


def test_a_result_keeps_its_trace_through_json():
    trace = [BlockEntry(1, 9, 9, time_s=0.1), BlockEntry(2, 9, 8, 5, 4, 0.5, 0.2), PoseGuidedEntry(2, 6, 0.01)]
    d = _result(trace).to_dict()
    assert d["iterations"] == [e.to_dict() for e in trace]
    assert MatchResult.from_dict(d).iterations == trace
    assert trace_from_dicts(d["iterations"]) == trace


def test_selection_indexes_every_tensor_of_a_state_along_the_keypoint_axis():
    x = torch.arange(5 * 3).reshape(1, 5, 3).float()
    rotary = x[None, :, None].expand(2, 1, 1, 5, 3)  # laid out like LightGlue's encodings
    keep = torch.tensor([0, 3])
    assert torch.equal(select_keypoints(x, keep), x[:, keep])
    x_kept, rotary_kept = select_keypoints((x, rotary), keep)
    assert torch.equal(x_kept, x[:, keep]) and torch.equal(rotary_kept, rotary[:, :, :, keep])


class TwoTensorState(torch.nn.Module):
    """IMP behind a per-image state of two tensors, the second laid out like LightGlue's rotary
    encodings (2, 1, 1, N, D) and holding a copy of the features: a block checks that pooling
    kept the two aligned, keypoint by keypoint."""

    def __init__(self, imp: IMP):
        super().__init__()
        self.imp, self.config = imp, imp.config
        self.checked = 0

    @staticmethod
    def _state(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return x, x[None, :, None].expand(2, -1, 1, -1, -1).clone()

    def _features(self, state: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        x, copy = state
        assert torch.equal(copy[0, :, 0], x) and torch.equal(copy[1, :, 0], x)
        self.checked += 1
        return x

    def encode(self, kpts, scores, descriptors, size):
        return self._state(self.imp.encode(kpts, scores, descriptors, size))

    def block(self, index, s0, s1, reduce, fast, workspace):
        x0, x1, attention = self.imp.block(index, self._features(s0), self._features(s1), reduce, fast, workspace)
        return self._state(x0), self._state(x1), attention

    def assign(self, index, s0, s1, *, fast, workspace, accumulate):
        return self.imp.assign(index, s0[0], s1[0], fast=fast, workspace=workspace, accumulate=accumulate)


def test_a_network_with_a_richer_state_plugs_into_the_loop_and_pools_alike():
    image0 = cv2.cvtColor(cv2.imread(str(DATA / "herzjesu_0.jpg")), cv2.COLOR_BGR2RGB)
    h, w = image0.shape[:2]
    crop = np.ascontiguousarray(image0[: h // 2, : w // 2])  # most of image 0 has no partner: EIMP prunes
    imp = IMP(IMPConfig(num_blocks=4))
    for head in imp.assignments:
        head.dustbin.data.fill_(45.0)
    opts = dict(mode="eimp", max_keypoints=512, resize=None, early_stop=False, first_pose_block=1,
                min_pool_keypoints=64, threads=1)
    plain = Matcher(model=imp, **opts)
    feats = plain.extract_pair(image0, crop)
    expected = plain.match_features(*feats)
    wrapped = TwoTensorState(imp)
    got = Matcher(model=imp, **opts)
    got.model = wrapped  # the loop reads the network through encode, block and assign only
    result = got.match_features(*feats)
    assert expected.blocks[-1].keypoints0 < expected.blocks[0].keypoints0  # pooling did prune
    assert wrapped.checked == 2 * 4  # both images, every block
    assert np.array_equal(result.matches, expected.matches) and np.array_equal(result.scores, expected.scores)
    strip = [{k: v for k, v in e.to_dict().items() if k != "time_s"} for e in result.iterations]
    assert strip == [{k: v for k, v in e.to_dict().items() if k != "time_s"} for e in expected.iterations]
