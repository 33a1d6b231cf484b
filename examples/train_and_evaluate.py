"""Train HEPN on Rendezvous from Python, with team-aware evaluation during training, then reload it.

python examples/train_and_evaluate.py                 # about two minutes on 2 CPU cores
python examples/train_and_evaluate.py --steps 3200 --eval-every 1    # a quick smoke run
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from sb3_hepn import HEPNPPO, EvalCallback, evaluate_policy, make_vec_env


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=200_000, help="training budget in agent-steps")
    parser.add_argument("--eval-every", type=int, default=4, help="rollouts (of 200 steps) between evaluations")
    parser.add_argument("--out", default="runs/example", help="folder for the model and the evaluations")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)

    env_kwargs = dict(n_agents=4, visual_range=1.0)
    venv = make_vec_env("rendezvous", n_envs=4, env_kwargs=env_kwargs, seed=0)  # 16 rows: copies x agents
    eval_env = make_vec_env("rendezvous", n_envs=2, env_kwargs=env_kwargs, seed=100)
    model = HEPNPPO("HEPNPolicy", venv, seed=0)  # the layout comes from the VecEnv; Table 1 settings
    # team episodes (not agent rows), every --eval-every rollouts of n_steps = 200 steps
    callback = EvalCallback(
        eval_env,
        n_eval_episodes=4,
        eval_freq=args.eval_every * model.n_steps,
        log_path=str(out),
        best_model_save_path=str(out),
    )
    model.learn(args.steps, callback=callback)
    model.save(out / "model.zip")

    loaded = HEPNPPO.load(out / "model.zip", env=venv)
    mean, std = evaluate_policy(loaded, eval_env, n_eval_episodes=4)
    print(f"team return over 4 episodes: {mean:.1f} +/- {std:.1f} (saved {out / 'model.zip'})")


if __name__ == "__main__":
    main()
