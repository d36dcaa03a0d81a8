"""A driver's run of a cell as a GIF or MP4, with the OCP optimum drawn as a translucent ghost car in the same frame.

    python -m eval.video --tyre 4 --layout awd         # the shipped driver -> results/videos/tyre4_awd.gif
    python -m eval.video --tyre 1 --layout rwd --driver sac --out /tmp/dry_rwd.mp4 --fps 25
    python -m eval.video --tyre 2 --layout fwd --driver reference --width 480 --colours 64

``--driver`` takes the leaderboard's names and specs (:mod:`eval.drivers`): ``sac-es`` (the default: the shipped
driver, :func:`agents.load`), ``sac``, ``reference``, ``ocp``, ``run:<name>``, ``path/to/model.zip`` or
``package.module:function``. The driver drives the nominal start (Table 3) once; its states and the optimum's
(``uturn_env.ocp.load_optimum``) are interpolated linearly at the frame times ``k / fps`` and drawn by
:class:`uturn_env.render.GhostRenderer`. The clip runs until the later of the two finishes (or the driver's run
ends), then holds the last frame ``--hold`` seconds. GIFs are written with Pillow (a matplotlib dependency), MP4
with imageio and imageio-ffmpeg (``pip install "uturn-gym[video]"``).

A clip made into ``results/videos/`` (no ``--out``) is recorded in ``results/videos/videos.{json,md}``: the
command that made it, the driver (and the sha256 of its weights, for the shipped ones), its time and the
optimum's. The README's clip table comes from ``videos.md``, and a test checks that each clip there shows the
driver shipped now.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from uturn_env import TYRES, UTurnEnv
from uturn_env.dynamics import N_SIM, N_STATES, SN, SS, STEER, TORQUE
from uturn_env.evaluation import Episode, rollout
from uturn_env.files import atomic_path, write_atomic
from uturn_env.ocp import OCPResult, load_optimum
from uturn_env.render import GhostRenderer
from uturn_env.road import Road

DEFAULT_DRIVER = "sac-es"
#: Where the README's clips live, and their record (what each clip shows; written by :func:`record_clip`).
VIDEOS = Path(__file__).resolve().parents[1] / "results" / "videos"
INDEX_JSON, INDEX_MD = "videos.json", "videos.md"


def make_driver(spec: str, tyre: int, layout: str) -> Any:
    """The driver of ``spec`` (a leaderboard name or a plug-in spec, :mod:`eval.drivers`) for one cell."""
    from eval.drivers import BUILTIN_NAMES, DriverSpecError, builtin_sources, plugin_source

    if spec in BUILTIN_NAMES or spec.startswith("run:"):
        sources = builtin_sources([spec])
    else:
        sources = [plugin_source(spec)]
    for source in sources:
        driver = source.make(tyre, layout)
        if driver is not None:
            return driver
    raise DriverSpecError(f"--driver {spec!r} has no driver for tyre {tyre}, layout {layout!r}")


def drive(driver: Any, tyre: int, layout: str) -> Episode:
    """One run of ``driver`` from the nominal start, at the env's control period (as on the leaderboard)."""
    from eval.drivers import check_control_period

    env = UTurnEnv(tyre, layout)
    check_control_period(getattr(driver, "__name__", type(driver).__name__), driver, env.control_period)
    return rollout(env, driver, seed=0)


def episode_states(episode: Episode, times: np.ndarray) -> np.ndarray:
    """The run's 14 states, steer and torque (N_SIM,) linearly interpolated at ``times`` (held at the ends)."""
    table = np.column_stack((episode.states, episode.steer, episode.torque))
    return np.column_stack([np.interp(times, episode.t, table[:, i]) for i in range(N_SIM)])


def optimum_states(optimum: OCPResult, times: np.ndarray) -> np.ndarray:
    """The optimum's 14 states, steer and torque (N_SIM,) linearly interpolated at ``times`` (held at the ends)."""
    z = np.zeros((len(times), N_SIM))
    for i in range(N_STATES):
        z[:, i] = np.interp(times, optimum.t, optimum.states[:, i])
    z[:, STEER] = np.interp(times, optimum.t, optimum.steer)
    z[:, TORQUE] = np.interp(times, optimum.t, optimum.torque)
    return z


def positions(road: Road, z: np.ndarray) -> list[tuple[float, float]]:
    """Global (x, y) of the centre of mass for each row of ``z``."""
    x, y = road.to_global(z[:, SS], z[:, SN])
    return list(zip(x.tolist(), y.tolist()))


def frame_times(episode: Episode, optimum: OCPResult, fps: float, hold: float) -> np.ndarray:
    """``k / fps`` from 0 to the later end of the two runs, then ``hold`` s more of the last time."""
    end = max(float(episode.time if episode.finished else episode.t[-1]), float(optimum.manoeuvre_time))
    times = np.arange(0.0, end, 1.0 / fps)
    times = np.append(times, end)
    return np.concatenate((times, np.full(int(round(hold * fps)), end)))


def caption(name: str, episode: Episode, optimum: OCPResult) -> str:
    mine = f"{episode.time:.3f} s" if episode.finished else f"{episode.termination} at {episode.t[-1]:.2f} s"
    return f"red: {name}  {mine}\nghost: OCP optimum  {optimum.manoeuvre_time:.3f} s"


def render_frames(episode: Episode, optimum: OCPResult, road: Road, model: Any, times: np.ndarray,
                  label: str | None = None, ghost: bool = True) -> Iterator[np.ndarray]:
    """RGB frames (H, W, 3) uint8 of the run at ``times``, with the optimum as a ghost unless ``ghost=False``."""
    renderer = GhostRenderer(road, model, label=label)
    mine, best = episode_states(episode, times), optimum_states(optimum, times)
    my_path, best_path = positions(road, mine), positions(road, best)
    try:
        for k, t in enumerate(times):
            upto = int(np.searchsorted(times, t, side="right"))  # held frames keep the whole path
            yield renderer.draw(mine[k], my_path[:upto], float(t), ghost=best[k] if ghost else None,
                                ghost_path=best_path[:upto])
    finally:
        renderer.close()


def _shrink(frame: np.ndarray, width: int | None) -> np.ndarray:
    if not width or width >= frame.shape[1]:
        return frame
    from PIL import Image

    height = int(round(frame.shape[0] * width / frame.shape[1]))
    return np.asarray(Image.fromarray(frame).resize((width, height), Image.Resampling.LANCZOS))


def write_video(frames: Sequence[np.ndarray], out: Path, fps: float, colours: int = 256) -> Path:
    """Write ``frames`` to ``out`` (.gif: one shared palette of ``colours`` colours, looping; .mp4: H.264)."""
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".mp4", ".m4v", ".mov", ".mkv"):
        raise SystemExit(f"--out {str(out)!r}: use .gif or .mp4")
    with atomic_path(out) as tmp:
        _encode(frames, tmp, suffix, fps, colours)
    return out


def _encode(frames: Sequence[np.ndarray], path: Path, suffix: str, fps: float, colours: int) -> None:
    if suffix == ".gif":
        from PIL import Image

        # one palette for the whole clip, no dithering: static pixels stay identical from frame to frame, so the
        # GIF stores only what moved. The palette is cut from the first frame plus, weighted alike, the pixels that
        # moved in every 4th frame (the cars are small: from whole frames alone they would lose their colours).
        first = frames[0].reshape(-1, 3)
        moved = [f.reshape(-1, 3)[(f != frames[0]).any(axis=2).ravel()] for f in frames[::4]]
        moving = np.concatenate(moved) if moved else first[:0]
        repeat = max(1, len(first) // max(len(moving), 1))
        sample = np.concatenate((first, np.tile(moving, (repeat, 1)))).reshape(-1, 1, 3)
        palette = Image.fromarray(sample).quantize(colors=colours, method=Image.Quantize.MEDIANCUT)
        images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
        duration = int(round(1000.0 / fps))
        images[0].save(path, save_all=True, append_images=images[1:], duration=duration, loop=0, optimize=False,
                       disposal=1)
    else:
        try:
            import imageio.v3 as iio

            iio.imwrite(path, np.stack(frames), extension=suffix, fps=fps, codec="libx264", macro_block_size=8,
                        plugin="FFMPEG")
        except (ImportError, ValueError, RuntimeError) as err:
            raise SystemExit(f'writing {suffix} needs imageio and imageio-ffmpeg (pip install "uturn-gym[video]"): '
                             f"{err}") from err


def make_video(tyre: int, layout: str, driver: str = DEFAULT_DRIVER, out: Path | None = None, fps: float = 20.0,
               hold: float = 1.0, width: int | None = None, colours: int = 256) -> tuple[Path, Episode, int]:
    """Drive, render and write one clip; returns (path, the driver's run, number of frames)."""
    if fps <= 0 or not math.isfinite(fps):
        raise ValueError(f"fps must be > 0, got {fps!r}")
    optimum = load_optimum(tyre, layout)
    env = UTurnEnv(tyre, layout)
    episode = drive(make_driver(driver, tyre, layout), tyre, layout)
    times = frame_times(episode, optimum, fps, hold)
    label = caption(driver, episode, optimum) + f"\n{TYRES[int(tyre)].name}, {layout.upper()}"
    frames = [_shrink(f, width) for f in render_frames(episode, optimum, env.road, env.model, times, label)]
    out = Path(out) if out is not None else VIDEOS / f"tyre{int(tyre)}_{layout}.gif"
    return write_video(frames, out, fps, colours), episode, len(frames)


def record_clip(path: Path, tyre: int, layout: str, driver: str, episode: Episode, command: str) -> dict[str, Any]:
    """Add (or replace) the row of the clip ``path`` in :data:`VIDEOS`' videos.json and rewrite
    videos.md from it, atomically; returns the row. The shipped drivers (``sac-es``, ``sac``) are recorded with the
    sha256 of their weights, so that a clip of a driver shipped since can be told apart."""
    import agents
    from eval.envelope_draw import weights_digest

    index = VIDEOS / INDEX_JSON
    rows = {r["file"]: r for r in json.loads(index.read_text())} if index.exists() else {}
    shipped = driver in agents.VARIANTS
    row = {"file": Path(path).name, "tyre": int(tyre), "layout": layout, "driver": driver,
           "weights": weights_digest(agents.model_folder(tyre, layout, driver)) if shipped else None,
           "time": float(episode.time) if episode.finished else None, "termination": episode.termination,
           "optimum": float(load_optimum(tyre, layout).manoeuvre_time), "command": command}
    rows[row["file"]] = row
    ordered = sorted(rows.values(), key=lambda r: r["file"])
    write_atomic(index, json.dumps(ordered, indent=2) + "\n")
    write_atomic(VIDEOS / INDEX_MD, index_markdown(ordered))
    return row


def index_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """videos.md: one line per recorded clip."""
    lines = ["# The clips in results/videos", "",
             "Written by `python -m eval.video` for each clip made into this folder (see its docstring): the driver's "
             "nominal run (Table 3 start) against the OCP optimum.", "",
             "| clip | cell | driver | time [s] | optimum [s] | gap [%] | made by |",
             "|---|---|---|---:|---:|---:|---|"]
    for r in rows:
        time = f"{r['time']:.3f}" if r["time"] is not None else f"DNF ({r['termination']})"
        gap = f"{100 * (r['time'] / r['optimum'] - 1):+.2f}" if r["time"] is not None else "-"
        lines.append(f"| `{r['file']}` | {TYRES[r['tyre']].name}, {r['layout'].upper()} | {r['driver']} | {time} | "
                     f"{r['optimum']:.3f} | {gap} | `{r['command']}` |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eval.video", description=__doc__.split("\n\n")[0])
    parser.add_argument("--tyre", type=int, default=4, choices=sorted(TYRES), help="surface 1-4 (default 4, gravel)")
    parser.add_argument("--layout", default="awd", choices=("awd", "fwd", "rwd"), help="transmission (default awd)")
    parser.add_argument("--driver", default=DEFAULT_DRIVER,
                        help="sac-es (default), sac, reference, ocp, run:<name>, model.zip or module:function")
    parser.add_argument("--out", type=Path, default=None,
                        help="output .gif or .mp4 (default results/videos/tyre<T>_<layout>.gif)")
    parser.add_argument("--fps", type=float, default=20.0, help="frames per second of clip time (default 20)")
    parser.add_argument("--hold", type=float, default=1.0, help="seconds the last frame is held (default 1)")
    parser.add_argument("--width", type=int, default=None, help="scale frames down to this width [px] (default 640)")
    parser.add_argument("--colours", type=int, default=256, help="GIF palette size, 2-256 (default 256)")
    args = parser.parse_args(argv)
    if not 2 <= args.colours <= 256:
        parser.error("--colours must be within 2-256")
    path, episode, count = make_video(args.tyre, args.layout.lower(), args.driver, args.out, args.fps, args.hold,
                                      args.width, args.colours)
    if args.out is None:  # a clip of results/videos: recorded with the command that made it
        record_clip(path, args.tyre, args.layout.lower(), args.driver, episode,
                    shlex.join(["python", "-m", "eval.video", *(sys.argv[1:] if argv is None else argv)]))
    result = f"{episode.time:.3f} s" if episode.finished else episode.termination
    print(f"{path}: {count} frames at {args.fps:g} fps, {path.stat().st_size / 1024:.0f} KiB "
          f"(driver {args.driver}: {result})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
