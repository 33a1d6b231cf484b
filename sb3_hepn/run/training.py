"""A training run: ``runs/<task>/<algo>_seed<k>/``, its episode log, interrupts, checkpoints, curves.

A run directory holds (see :mod:`sb3_hepn.run.run_files` for the files' guarantees):

- ``config.yml``: the resolved config; ``model.zip``: the final model;
- ``checkpoints/ckpt_<agent_steps>.zip`` and ``checkpoints/manifest.json``;
- ``returns.csv``: one row per finished team episode (written as they finish);
- ``tb/``: TensorBoard logs; ``learning_curve.png``: team return against agent-steps;
- ``.lock``: held by the training that uses the directory.
"""

from __future__ import annotations

import csv
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from envs.scoring import yardstick
from sb3_hepn.common.files import atomic_write
from sb3_hepn.run.config import RunConfig
from sb3_hepn.run.models import build_model, resume_model
from sb3_hepn.run.run_files import (
    check_resumed_config,
    check_unlocked,
    latest_checkpoint,
    lock_run_directory,
    model_identity,
    remove_temporaries,
    run_directory,
    run_state,
    save_checkpoint,
    save_model,
    write_config,
)


# ---------------------------------------------------------------------- returns.csv
class TeamReturnLogger(BaseCallback):
    """Append every finished team episode to ``returns.csv`` (flushed at once)."""

    FIELDS = ("agent_steps", "env_steps", "team_return", "length", "wall_seconds")

    def __init__(self, path: Path, n_agents: int) -> None:
        super().__init__()
        self.path, self.n_agents = path, n_agents
        new = not path.exists()
        # wall-clock seconds of training, continued from the last row of a resumed run
        rows = [] if new else list(csv.reader(path.read_text().splitlines()[-1:]))
        self._offset = float(rows[0][-1]) if rows and len(rows[0]) == len(self.FIELDS) and rows[0][0].isdigit() else 0.0
        self._start = time.perf_counter()
        self._file = path.open("a", newline="")
        self._writer = csv.writer(self._file)
        if new:
            self._writer.writerow(self.FIELDS)
            self._file.flush()

    @classmethod
    def truncate(cls, path: Path, agent_steps: int) -> int:
        """Drop the rows of the episodes that ended after ``agent_steps`` (a run resumed from there
        plays them again) and a last row a kill left half-written (no line end), rewriting the file
        atomically.

        :param path: the ``returns.csv``
        :param agent_steps: the step counter of the checkpoint the run resumes from
        :return: the number of rows dropped
        """
        if not path.is_file():
            return 0
        lines = path.read_text().splitlines(keepends=True)
        partial = bool(lines) and not lines[-1].endswith("\n")
        rows = list(csv.reader(lines[:-1] if partial else lines))
        has_header = rows[:1] == [list(cls.FIELDS)]
        body = rows[1:] if has_header else rows
        keep = [r for r in body if len(r) == len(cls.FIELDS) and r[0].isdigit() and int(r[0]) <= agent_steps]
        if len(keep) < len(body) or not has_header or partial:

            def write(tmp: Path) -> None:
                with tmp.open("w", newline="") as file:
                    csv.writer(file).writerows([cls.FIELDS, *keep])

            atomic_write(path, write)
        return len(body) - len(keep) + partial

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", []):
            episode = info.get("episode")
            if episode is not None:
                steps = self.num_timesteps
                seconds = self._offset + time.perf_counter() - self._start
                self._writer.writerow(
                    (steps, steps // self.n_agents, f"{episode['r']:.6g}", episode["l"], f"{seconds:.2f}")
                )
                self._file.flush()
        return True

    def close(self) -> None:
        self._file.close()


# ---------------------------------------------------------------------- interrupts
class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT, SIGTERM or SIGHUP stopped a training at an update boundary, after saving ``checkpoint``.

    :param checkpoint: the checkpoint saved at the boundary
    :param signum: the signal
    """

    def __init__(self, checkpoint: Path, signum: int) -> None:
        super().__init__(f"{signal.Signals(signum).name}: saved {checkpoint}")
        self.checkpoint, self.signum = checkpoint, signum


class StopRequest:
    """While active (``with``, in the main thread), SIGINT, SIGTERM and SIGHUP (a closed terminal)
    ask training to stop.

    The first signal sets :attr:`signum`, and training stops at the next update boundary (see
    :class:`PeriodicCheckpoint`); a second one raises ``KeyboardInterrupt`` at once. A signal the
    process inherited as ignored stays ignored, as Unix tools leave it: under ``nohup`` (SIGHUP
    ignored) a closed terminal does not stop the training, nor Ctrl-C a background job of a
    script (SIGINT ignored). The previous handlers are restored on exit.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():  # the only thread that may set handlers
            self._previous = {
                s: signal.signal(s, self._handle) for s in self.SIGNALS if signal.getsignal(s) is not signal.SIG_IGN
            }
        return self

    def __exit__(self, *exc_info: Any) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)
        self._previous = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum
        # os.write: print() is not safe inside a signal handler
        os.write(2, b"\nstopping after this update (signal again to stop at once, without a checkpoint)\n")


class PeriodicCheckpoint(BaseCallback):
    """Save ``checkpoints/ckpt_<agent_steps>.zip`` at update boundaries (the start of a rollout;
    off-policy, of each ``train_freq`` collection, after the updates of the last one): every
    ``every`` agent-steps, and when ``stop`` was signalled (then raise :class:`TrainingInterrupted`).

    At a boundary the model, its optimizers and its step counter are consistent, so a run resumed
    from any checkpoint performs exactly the updates of an uninterrupted one.

    :param directory: the checkpoint directory
    :param every: agent-steps between checkpoints
    :param stop: the signals that stop the training (``None``: none)
    :param identity: what the model is, recorded in each checkpoint
        (:func:`~sb3_hepn.run.run_files.model_identity`)
    """

    def __init__(
        self, directory: Path, every: int, stop: StopRequest | None = None, identity: dict[str, Any] | None = None
    ) -> None:
        super().__init__()
        self.directory, self.every, self.stop, self.identity = directory, max(1, int(every)), stop, identity
        self._last = 0

    def _on_training_start(self) -> None:
        self._last = self.num_timesteps

    def _on_rollout_start(self) -> None:
        signum = None if self.stop is None else self.stop.signum
        if signum is not None or self.num_timesteps - self._last >= self.every:
            path = save_checkpoint(self.model, self.directory, self.identity)
            self._last = self.num_timesteps
            if signum is not None:
                raise TrainingInterrupted(path, signum)

    def _on_step(self) -> bool:
        return True


# ---------------------------------------------------------------------- training
def smoothing_window(n: int) -> int:
    """Episodes per moving mean: about the square root of their number (1 for a handful, 10 for
    a hundred, at most 100), so that short runs keep their shape and long ones are not noise."""
    return int(min(100, max(1, round(np.sqrt(n)))))


def plot_learning_curve(
    csv_path: Path, png_path: Path, title: str, yardstick: tuple[float, float] | None = None
) -> None:
    """Plot ``returns.csv`` to ``png_path`` (atomically): every team episode and a moving mean
    against agent-steps (the unit of the budget and of TensorBoard), with the normalised score on
    the right axis when the task has a reference.

    :param csv_path: the run's ``returns.csv`` (an empty plot without it)
    :param png_path: the PNG to write
    :param title: the plot's title
    :param yardstick: ``(R_reference, R_random)`` of the run's env (:func:`envs.scoring.yardstick`)
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(csv_path.open())) if csv_path.exists() else []
    fig, ax = plt.subplots(figsize=(6.4, 4))
    if rows:
        steps = np.array([float(r["agent_steps"]) for r in rows])
        returns = np.array([float(r["team_return"]) for r in rows])
        ax.plot(steps, returns, ".", alpha=0.3, label="team episodes")
        window = smoothing_window(len(returns))
        smooth = np.convolve(returns, np.ones(window) / window, mode="valid")
        ax.plot(steps[window - 1 :], smooth, "-", label=f"mean of {window}")
        ax.legend(loc="lower right")
    if yardstick is not None:
        reference, random = yardstick
        span = reference - random
        right = ax.secondary_yaxis("right", functions=(lambda r: (r - random) / span, lambda s: random + s * span))
        right.set_ylabel("normalised score (0 random, 1 reference)")
    ax.set_xlabel("agent-steps (SB3 timesteps: env steps x agents x copies)")
    ax.set_ylabel("team return")
    ax.set_title(title)
    fig.tight_layout()
    atomic_write(png_path, lambda tmp: fig.savefig(tmp, dpi=100, format="png"))
    plt.close(fig)


def train(
    config: RunConfig,
    seed: int = 0,
    runs_root: str | Path = "runs",
    resume: bool = False,
    checkpoint_every: int | None = None,
    progress_bar: bool = True,
    verbose: int = 0,
    tensorboard_log: str | Path | None = None,
) -> Path:
    """Train (or resume) the run of ``config`` and return its directory.

    The run directory is locked for the whole training. SIGINT (Ctrl-C), SIGTERM or SIGHUP stops the
    training at the next update boundary, saves a checkpoint there and raises
    :class:`TrainingInterrupted` (a ``KeyboardInterrupt``); a second signal stops at once without
    one. ``resume=True`` continues from the newest readable checkpoint this run wrote (weights,
    optimizers, ValueNorm, step counter and schedules; an off-policy run's entropy coefficient and
    replay buffer too), drops the ``returns.csv`` rows after it,
    and accepts a config that differs from the run's in ``n_timesteps`` only; a run that stopped
    before its first checkpoint starts again from step 0. Every model zip records what it is
    (:func:`~sb3_hepn.run.run_files.model_identity`).

    :param config: the validated config
    :param seed: the run's seed
    :param runs_root: root of the run directories
    :param resume: continue the run in its directory
    :param checkpoint_every: agent-steps between checkpoints (default: 10% of the run)
    :param progress_bar: show SB3's progress bar
    :param verbose: SB3's verbosity
    :param tensorboard_log: the TensorBoard folder (default: ``tb/`` in the run directory)
    :raises FileExistsError: the run exists and ``resume`` is false, or another training holds it
    :raises FileNotFoundError: nothing (readable) to resume
    :raises ConfigError: a resumed config that differs, or a checkpoint the run did not write
    """
    run_dir = run_directory(runs_root, config.task, config.algo, seed)
    ckpt_dir = run_dir / "checkpoints"
    csv_path = run_dir / "returns.csv"
    if resume and not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir}: no run to resume; train without --resume")
    if run_dir.is_dir():  # refuse before the lock, which would leave its file behind; checked again under it
        check_unlocked(run_dir)
        _check_state(run_dir, run_state(run_dir), resume)
    with lock_run_directory(run_dir):
        state = run_state(run_dir)
        _check_state(run_dir, state, resume)
        ckpt_dir.mkdir(exist_ok=True)
        remove_temporaries(run_dir, ckpt_dir)
        tensorboard_log = str(run_dir / "tb" if tensorboard_log is None else tensorboard_log)
        if resume and (run_dir / "config.yml").is_file():
            check_resumed_config(run_dir, config, seed)
        if state == "resumable":
            model = resume_model(ckpt_dir, config, seed, tensorboard_log=tensorboard_log, verbose=verbose)
        else:
            if state == "started":
                print(f"{run_dir}: no checkpoint yet: the run starts again from step 0")
            model = build_model(config, seed, tensorboard_log=tensorboard_log, verbose=verbose)
        TeamReturnLogger.truncate(csv_path, model.num_timesteps)
        write_config(run_dir, config, seed)
        identity = model_identity(config, model.observation_space.shape[0])
        every = checkpoint_every or max(config.n_timesteps // 10, 1)
        returns = TeamReturnLogger(csv_path, model.env.n_agents)
        stop = StopRequest()
        callbacks = CallbackList([returns, PeriodicCheckpoint(ckpt_dir, every, stop, identity)])
        remaining = config.n_timesteps - model.num_timesteps
        try:
            with stop:
                if remaining > 0:
                    model.learn(
                        remaining,
                        callback=callbacks,
                        reset_num_timesteps=state != "resumable",
                        tb_log_name="tb",
                        progress_bar=progress_bar,
                    )
                save_checkpoint(model, ckpt_dir, identity)  # before model.zip: a kill in between loses nothing
                atomic_write(run_dir / "model.zip", lambda tmp: save_model(model, tmp, identity))
        except TrainingInterrupted as exc:
            print(f"\ninterrupted: saved {exc.checkpoint}; continue with --resume")
            raise
        except KeyboardInterrupt:
            newest = latest_checkpoint(ckpt_dir)
            print(f"\ninterrupted: no checkpoint saved; --resume continues from {newest or 'step 0'}")
            raise
        finally:
            _finish_logs(returns, csv_path, run_dir, config, seed)
    return run_dir


def _check_state(run_dir: Path, state: str, resume: bool) -> None:
    """Refuse what ``train`` may not do with a run directory in ``state``, naming the way forward.

    :raises FileExistsError: training anew over a run's files
    :raises FileNotFoundError: resuming what holds no run, or a finished run without checkpoints
    """
    finished = (
        f"{run_dir}: a finished run (model.zip) with no checkpoint to resume from: train into another "
        "--log-folder or --seed, or move model.zip away to train this run again"
    )
    if state == "finished":
        raise (FileNotFoundError if resume else FileExistsError)(finished)
    if resume:
        if state == "new":
            raise FileNotFoundError(f"{run_dir}: no run to resume; train without --resume")
        return
    if state == "resumable":
        newest = latest_checkpoint(run_dir / "checkpoints")
        raise FileExistsError(
            f"{run_dir}: run exists (newest checkpoint {newest.name}); pass --resume to continue "
            "it, or remove the directory"
        )
    if state == "started":
        raise FileExistsError(
            f"{run_dir}: a run that stopped before its first checkpoint (nothing to resume): pass "
            "--resume to start it again from step 0, or remove the directory"
        )


def _finish_logs(returns: TeamReturnLogger, csv_path: Path, run_dir: Path, config: RunConfig, seed: int) -> None:
    """Close the episode log and draw the learning curve, even after a failure; a failure here
    (a full disk) is one warning line, so that it never hides the error that stopped the run."""
    try:
        returns.close()
        title = f"{config.task} / {config.algo} / seed {seed}"
        plot_learning_curve(
            csv_path, run_dir / "learning_curve.png", title, yardstick(config.task, config.env_kwargs, list(range(10)))
        )
    except OSError as exc:
        print(f"warning: {run_dir}: could not write the learning curve ({exc.strerror or exc})", file=sys.stderr)
