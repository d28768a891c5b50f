"""pdms.epdms_frames: extended comfort from per-token rows and frames (what `pdms-eval --metric epdms` does at the
end of a run) equals `pdms.epdms.add_extended_comfort` on the same scores, bit for bit; frames files round-trip.

One log of the official v2.2 cache folder (11 tokens): both candidates, EC paired along the log."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pdms.csv_io import read_trajectories
from pdms.epdms import add_extended_comfort, score_epdms
from pdms.epdms_frames import ECFrame, add_extended_comfort_rows, read_ec_frames, write_ec_frames
from pdms.navsim_cache import load_scene

from navsim_world import CANDIDATES, GOLDEN, needs_golden, metadata_rows

pytestmark = needs_golden
LOG = "synth-0078-00003-intersection"


@pytest.fixture(scope="module")
def scenes():
    root = GOLDEN / "v2.2" / "metric_cache"
    return [load_scene(root / log / "unknown" / token / "metric_cache.pkl", token, log)
            for token, log, _ in metadata_rows("v2.2") if log == LOG]


def _same_rows(a: list[dict], b: list[dict]) -> bool:
    def same(x, y):
        return x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y))

    return len(a) == len(b) and all(r.keys() == s.keys() and all(same(r[k], s[k]) for k in r) for r, s in zip(a, b))


@pytest.mark.parametrize("candidate", CANDIDATES)
def test_rows_and_frames_give_the_batch_scores(scenes, candidate, tmp_path):
    traj = read_trajectories(GOLDEN / "trajectories" / f"{candidate}.csv").trajectories
    results = [score_epdms(s, traj[s.token]) for s in scenes]
    rows = [row for r in results for row in r.rows()]
    assert all(math.isnan(r["two_frame_extended_comfort"]) for r in rows)  # per token: no EC yet
    frames = {s.token: ECFrame.of(s) for s in scenes}
    write_ec_frames(tmp_path / "frames.csv", frames)
    assert read_ec_frames(tmp_path / "frames.csv") == frames  # floats read back bit for bit

    expected = [row for r in add_extended_comfort(results) for row in r.rows()]
    shuffled = list(np.random.default_rng(0).permutation(len(rows)))  # the order rows arrive in does not matter
    got = add_extended_comfort_rows([rows[i] for i in shuffled], frames, traj)
    assert _same_rows(got, [expected[i] for i in shuffled])
    assert sum(not math.isnan(r["two_frame_extended_comfort"]) for r in got) == len(scenes) - 1
    # a token whose predecessor failed (invalid row) gets no EC, and its score drops EC's weight again
    paired = next(r for r in add_extended_comfort(results) if r.ec_previous_token is not None)
    broken = [dict(r, valid=False) if r["token"] == paired.ec_previous_token else r for r in rows]
    again = {r["token"]: r for r in add_extended_comfort_rows(broken, frames, traj)}
    assert math.isnan(again[paired.token]["two_frame_extended_comfort"])
    assert again[paired.token]["score"] == next(r["score"] for r in rows if r["token"] == paired.token)

def test_unreadable_frames_files_read_as_empty(tmp_path):
    assert read_ec_frames(tmp_path / "absent.csv") == {}
    (tmp_path / "bad.csv").write_text("not,a,frames,file\n")
    assert read_ec_frames(tmp_path / "bad.csv") == {}
