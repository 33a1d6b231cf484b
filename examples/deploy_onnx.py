"""Deploy a trained policy with ONNX: export the actor, then drive robots from motion-capture states.

The robot side needs only ``pip install sb3-hepn[deploy]`` (numpy, numba, gymnasium, pettingzoo,
onnxruntime: no torch, no Stable-Baselines3). Here the "robots" are simulated by the task env.

    python examples/deploy_onnx.py --model runs/rendezvous/hepn_seed0/model.zip
    python examples/deploy_onnx.py            # trains a tiny model first
"""

from __future__ import annotations

import argparse
from pathlib import Path
from tempfile import mkdtemp

import numpy as np

import envs
from sb3_hepn import HEPNPPO, Controller, make_vec_env
from sb3_hepn.deploy.onnx_export import check_onnx, export_actor_onnx


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", help="a HEPNPPO zip trained on Rendezvous with 4 agents (default: train a tiny one)")
    parser.add_argument("--onnx", default=str(Path(mkdtemp()) / "actor.onnx"), help="where to write the actor")
    parser.add_argument("--steps", type=int, default=100, help="control steps to simulate")
    args = parser.parse_args(argv)
    env_kwargs = dict(n_agents=4)
    if args.model:
        model = HEPNPPO.load(args.model, device="cpu")
    else:
        venv = make_vec_env("rendezvous", 2, env_kwargs, seed=0)
        model = HEPNPPO("HEPNPolicy", venv, n_steps=32, seed=0, policy_kwargs=dict(hidden_dim=16, message_dim=8))
        model.learn(32 * venv.num_envs)

    # training side: export and check that onnxruntime reproduces torch
    path = export_actor_onnx(model, args.onnx)
    print(f"exported {path}; max difference to torch: {check_onnx(path, model, task='rendezvous'):.1e}")

    # robot side: only the ONNX file and the task's constructor arguments
    controller = Controller.from_onnx(path, "rendezvous", env_kwargs)
    world = envs.rendezvous_v0.parallel_env(**env_kwargs, max_cycles=args.steps)
    world.reset(seed=0)
    spread = []
    while world.agents:
        positions, velocities = world.agent_positions, world.agent_velocities  # "motion capture"
        commands = controller.act(positions, velocities)  # (N, 2) velocity commands inside the action box
        world.step(dict(zip(world.agents, commands)))
        spread.append(float(np.linalg.norm(world.agent_positions - world.agent_positions.mean(0), axis=1).mean()))
    print(f"mean distance to the centroid: {spread[0]:.2f} at the start, {spread[-1]:.2f} after {len(spread)} steps")


if __name__ == "__main__":
    main()
