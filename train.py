"""Train a SAC driver for one cell of the U-turn benchmark.

    python train.py --tyre 4 --layout awd                 # per-cell defaults from agents/sac.toml
    python train.py --tyre 4 --layout awd --resume         # continue runs/tyre4_awd from its last checkpoint

The run folder (``--out``, default ``runs/tyre<T>_<layout>``) gets config.json, TensorBoard logs (tb/), the
evaluation history (eval.csv), checkpoints (model + replay buffer, every checkpoint_freq steps), the best evaluated
policy (best/) and the final one (final/). Kill it at any time; ``--resume`` continues the step count.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tyre", type=int, default=4, help="road surface: 1 dry, 2 wet, 3 dirt, 4 gravel (default 4)")
    p.add_argument("--layout", default="awd", help="drivetrain: fwd, rwd or awd (default awd)")
    p.add_argument("--timesteps", type=int, help="total environment steps (default: agents/sac.toml)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the run (default 0)")
    p.add_argument("--n-envs", type=int, help="parallel cars in the batched env (default: agents/sac.toml)")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda (default cpu)")
    p.add_argument("--out", type=Path, help="run folder (default runs/tyre<T>_<layout>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--learning-rate", type=float, help="Adam learning rate (default: agents/sac.toml)")
    p.add_argument("--learning-starts", type=int, help="env steps of uniform random actions before the first update "
                   "(default: agents/sac.toml)")
    p.add_argument("--gradient-steps", type=int, help="gradient steps per batched env step (default: agents/sac.toml)")
    p.add_argument("--target-entropy", type=float, help="SAC entropy target (default: agents/sac.toml)")
    p.add_argument("--n-steps", type=int, help="n-step returns of the critic targets (default: agents/sac.toml, 1)")
    p.add_argument("--gamma", type=float, help="discount factor per control step (default: agents/sac.toml)")
    p.add_argument("--noise-std", type=float, help="std of extra temporally correlated exploration noise on the "
                   "actions (default: agents/sac.toml, 0 = SAC's own noise only)")
    p.add_argument("--noise-time", type=float, metavar="S", help="correlation time [s] of that noise (default 0.3)")
    p.add_argument("--crash-penalty", type=float, metavar="S",
                   help="reward penalty [s] for leaving the road, stalling or spinning out (default: agents/sac.toml)")
    p.add_argument("--eval-freq", type=int, help="env steps between deterministic evaluations")
    p.add_argument("--checkpoint-freq", type=int, help="env steps between checkpoints")
    p.add_argument("--threads", type=int, help="torch threads (default 1)")
    p.add_argument("--init-from", help="start from the weights of another run's checkpoint (runs/<name>/checkpoints/"
                   "model.zip): transfer between cells; still pure RL, the replay buffer starts empty")
    p.add_argument("--start-spread", type=float, metavar="M",
                   help="spread the training starts over the first M metres of the road (reset option "
                        "distance_noise; default: agents/sac.toml, 0 = all at the start line)")
    p.add_argument("--start-speed-noise", type=float, metavar="MPS",
                   help="half-width [m/s] of the training start-speed noise (default: agents/sac.toml)")
    p.add_argument("--demo-episodes", type=int, metavar="N",
                   help="OCP-ASSISTED VARIANT (not pure RL): put N replays of the cell's optimum into the replay "
                        "buffer and behaviour-clone the actor on them first (default 0 = pure RL)")
    p.add_argument("--demo-noise", type=float, help="action-noise std of the demonstration replays (default 0.1)")
    p.add_argument("--bc-steps", type=int, help="behaviour-cloning steps on the demonstrations (default 2000)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (for logs)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    from agents.config import resolve
    from agents.training import train

    try:
        config = resolve(args.tyre, args.layout, {
            "timesteps": args.timesteps, "seed": args.seed, "n_envs": args.n_envs, "device": args.device,
            "gradient_steps": args.gradient_steps, "learning_rate": args.learning_rate,
            "learning_starts": args.learning_starts,
            "target_entropy": args.target_entropy, "n_steps": args.n_steps, "gamma": args.gamma,
            "crash_penalty": args.crash_penalty, "noise_std": args.noise_std, "noise_time": args.noise_time,
            "eval_freq": args.eval_freq, "checkpoint_freq": args.checkpoint_freq, "threads": args.threads,
            "init_from": args.init_from, "start_distance_noise": args.start_spread,
            "start_speed_noise": args.start_speed_noise, "demo_episodes": args.demo_episodes,
            "demo_action_noise": args.demo_noise, "bc_steps": args.bc_steps})
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / f"tyre{config.tyre}_{config.layout}"
    print(f"training SAC on tyre {config.tyre} / {config.layout} for {config.timesteps} steps -> {out}")
    try:
        train(config, out, resume=args.resume, progress_bar=not args.no_progress)
    except (FileExistsError, FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"done: best policy in {out / 'best'}, final in {out / 'final'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
