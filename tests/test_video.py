"""eval.video: a clip has one frame per frame time, and the optimum's ghost car is drawn where the optimum is."""

from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

from eval.video import drive, frame_times, make_driver, make_video, optimum_states, render_frames, write_video
from uturn_env import UTurnEnv
from uturn_env.dynamics import SN, SS
from uturn_env.ocp import load_optimum
from uturn_env.render import GhostRenderer, Renderer

TYRE, LAYOUT = 4, "awd"


@pytest.fixture(scope="module")
def run():
    """The reference driver's nominal run of gravel AWD (no torch needed), the optimum, the env."""
    episode = drive(make_driver("reference", TYRE, LAYOUT), TYRE, LAYOUT)
    return episode, load_optimum(TYRE, LAYOUT), UTurnEnv(TYRE, LAYOUT)


def test_gif_has_one_frame_per_frame_time(run, tmp_path):
    episode, optimum, _ = run
    out, _, count = make_video(TYRE, LAYOUT, "reference", tmp_path / "clip.gif", fps=2.0, hold=0.0)
    end = max(episode.time if episode.finished else episode.t[-1], optimum.manoeuvre_time)
    assert count == math.ceil(end * 2.0) + 1 == len(frame_times(episode, optimum, 2.0, 0.0))
    with Image.open(out) as gif:
        assert gif.n_frames == count
        assert gif.size == (640, 480)


def test_ghost_is_drawn_at_the_optimum(run):
    episode, optimum, env = run
    t = 3.0
    times = np.array([t])
    with_ghost = next(render_frames(episode, optimum, env.road, env.model, times))
    without = next(render_frames(episode, optimum, env.road, env.model, times, ghost=False))
    changed = np.argwhere((with_ghost != without).any(axis=2))
    assert len(changed) > 150
    # a car-sized blob of the changed pixels lies around the optimum's position at t (the rest is its dashed path)
    z = optimum_states(optimum, times)[0]
    x, y = env.road.to_global(np.array([z[SS]]), np.array([z[SN]]))
    view = GhostRenderer(env.road, env.model)
    centre = np.array(view.pixel(float(x[0]), float(y[0])))
    scale = view.pixel(1.0, 0.0)[1] - view.pixel(0.0, 0.0)[1]  # [px/m]
    near = np.linalg.norm(changed - centre, axis=1) < 3.0 * scale
    assert near.sum() > 150
    # and the ghost is not at the driver's position (the reference driver is seconds behind)
    mine = env.road.to_global(np.interp(t, episode.t, episode.ss), np.interp(t, episode.t, episode.states[:, SN]))
    assert np.linalg.norm(np.array(view.pixel(float(mine[0]), float(mine[1]))) - centre) > 5 * scale


def test_without_ghost_the_frame_is_the_plain_renderers(run):
    _, _, env = run
    z = env.sim_state
    path = [(0.0, 0.0), (5.0, 0.1)]
    plain = Renderer(env.road, env.model).draw(z, path, 1.0)
    assert np.array_equal(GhostRenderer(env.road, env.model).draw(z, path, 1.0), plain)


def test_mp4_frame_count(tmp_path):
    iio = pytest.importorskip("imageio.v3", reason="MP4 needs the [video] extra (imageio)")
    pytest.importorskip("imageio_ffmpeg", reason="MP4 needs the [video] extra (imageio-ffmpeg)")
    frames = [np.full((480, 640, 3), 40 * k, dtype=np.uint8) for k in range(5)]
    out = write_video(frames, tmp_path / "clip.mp4", fps=10.0)
    assert iio.imread(out, plugin="FFMPEG").shape[0] == 5


def test_a_clip_made_into_the_videos_folder_is_recorded_with_its_command(run, tmp_path, monkeypatch):
    import json

    import eval.video as video

    episode, optimum, _ = run
    monkeypatch.setattr(video, "VIDEOS", tmp_path)
    argv = ["--tyre", str(TYRE), "--layout", LAYOUT, "--driver", "reference", "--fps", "2", "--hold", "0"]
    assert video.main(argv) == 0
    other = video.make_video(TYRE, LAYOUT, "reference", tmp_path / "elsewhere.gif", fps=2.0, hold=0.0)[0]
    assert other.exists()  # an explicit --out is not a README clip: not recorded
    rows = json.loads((tmp_path / video.INDEX_JSON).read_text())
    assert [r["file"] for r in rows] == [f"tyre{TYRE}_{LAYOUT}.gif"] and (tmp_path / rows[0]["file"]).exists()
    row = rows[0]
    assert row["time"] == pytest.approx(episode.time, abs=1e-12) and row["optimum"] == optimum.manoeuvre_time
    assert row["weights"] is None and row["driver"] == "reference"  # not a shipped driver: no weights to name
    assert row["command"] == "python -m eval.video " + " ".join(argv)
    assert f"| `{row['file']}` |" in (tmp_path / video.INDEX_MD).read_text()


def test_the_readme_clips_show_the_drivers_shipped_now():
    """Each clip of the README is recorded, and its record names the weights of the driver shipped today, with that
    driver's nominal time on the leaderboard (another command's results file)."""
    import json
    import re

    import agents
    from eval.envelope_draw import weights_digest
    from eval.video import INDEX_JSON, VIDEOS

    readme = (VIDEOS.parents[1] / "README.md").read_text()
    shown = sorted(set(re.findall(r"\(results/videos/([\w.]+)\)", readme)))
    rows = {r["file"]: r for r in json.loads((VIDEOS / INDEX_JSON).read_text())}
    assert shown and set(shown) <= set(rows), set(shown) - set(rows)
    board = json.loads((VIDEOS.parent / "leaderboard.json").read_text())["rows"]
    for name in shown:
        row = rows[name]
        assert (VIDEOS / name).is_file() and row["driver"] in agents.VARIANTS
        assert row["weights"] == weights_digest(agents.model_folder(row["tyre"], row["layout"], row["driver"])), \
            f"{name} shows a driver no longer shipped: make it again with {row['command']}"
        nominal = next(b for b in board if (b["tyre"], b["layout"], b["driver"]) == (row["tyre"], row["layout"],
                                                                                      row["driver"]))
        # within a microsecond: the leaderboard rows of cells not re-run since were driven with other package
        # versions, which move a nominal run by ~1e-8 s (README, training section)
        assert row["time"] == pytest.approx(nominal["time_s"], abs=1e-6)
