"""Callbacks for :class:`~sb3_hepn.HEPNPPO`: team-aware evaluation and a progress bar that counts true."""

from __future__ import annotations

import os

import numpy as np
from stable_baselines3.common.callbacks import EvalCallback as SB3EvalCallback
from stable_baselines3.common.callbacks import ProgressBarCallback

from sb3_hepn.common.evaluation import evaluate_policy

__all__ = ["EvalCallback", "RolloutProgressBar"]


class RolloutProgressBar(ProgressBarCallback):
    """SB3's progress bar with its total rounded up to whole rollouts (``n_steps * n_envs``),
    which is what a run performs: SB3's own bar counts past its total (``201,600/200,000``)."""

    def _on_training_start(self) -> None:
        from tqdm.rich import tqdm

        rollout = self.model.n_steps * self.training_env.num_envs
        remaining = self.locals["total_timesteps"] - self.model.num_timesteps
        self.pbar = tqdm(total=-(-remaining // rollout) * rollout)

    def close(self) -> None:
        """Close the bar if it is open (what an interrupted ``learn`` needs: SB3 closes it only
        at the end of training)."""
        pbar = getattr(self, "pbar", None)
        if pbar is not None:
            pbar.close()  # a second close does nothing
        self.pbar = None


class EvalCallback(SB3EvalCallback):
    """SB3's ``EvalCallback`` that evaluates with :func:`sb3_hepn.evaluate_policy`: on a
    :func:`~sb3_hepn.make_vec_env` VecEnv, ``n_eval_episodes`` team episodes, their mean team
    return in ``eval/mean_reward`` (SB3's own counts every agent row as an episode).

    Same arguments and outputs as SB3's (``evaluations.npz``, ``best_model.zip``, the callbacks on
    a new best and after each evaluation), evaluated every ``eval_freq`` calls (one call is one
    step of all rows of the training VecEnv).
    """

    def _on_step(self) -> bool:
        if self.eval_freq <= 0 or self.n_calls % self.eval_freq:
            return True
        rewards, lengths = evaluate_policy(
            self.model,
            self.eval_env,
            n_eval_episodes=self.n_eval_episodes,
            render=self.render,
            deterministic=self.deterministic,
            return_episode_rewards=True,
            warn=self.warn,
        )
        if self.log_path is not None:
            self.evaluations_timesteps.append(self.num_timesteps)
            self.evaluations_results.append(rewards)
            self.evaluations_length.append(lengths)
            np.savez(
                self.log_path,
                timesteps=self.evaluations_timesteps,
                results=self.evaluations_results,
                ep_lengths=self.evaluations_length,
            )
        mean_reward, std_reward = float(np.mean(rewards)), float(np.std(rewards))
        self.last_mean_reward = mean_reward
        if self.verbose >= 1:
            print(f"Eval num_timesteps={self.num_timesteps}, team return={mean_reward:.2f} +/- {std_reward:.2f}")
        self.logger.record("eval/mean_reward", mean_reward)
        self.logger.record("eval/mean_ep_length", float(np.mean(lengths)))
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(self.num_timesteps)
        continue_training = True
        if mean_reward > self.best_mean_reward:
            self.best_mean_reward = mean_reward
            if self.best_model_save_path is not None:
                self.model.save(os.path.join(self.best_model_save_path, "best_model"))
            if self.callback_on_new_best is not None:
                continue_training = self.callback_on_new_best.on_step()
        if self.callback is not None:
            continue_training = continue_training and self._on_event()
        return continue_training
