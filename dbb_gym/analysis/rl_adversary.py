"""``dbb-gym falsify --adversary rl``: PPO trained under the shield to bring the sheet close.

A learning adversary finds what the scripted ones do not (the leaks of docs/safety.md were
all found by learning policies first). This one is rewarded for the sheet's closeness to
the obstacles under the shield, ``r = -min(clearance, 2 m) / 2 m`` per step, with a bonus
of 1 on a violation step, on tasks drawn uniformly from the falsifier's kinds (the
generator's traps and one obstacle on the route, :data:`~dbb_gym.engine.generator.
TASK_KINDS`), so that it learns to push, deform and swing the sheet into the obstacles as
far as the shield lets it. Every training step is counted (violation steps, certified
violation steps, broken promises); the trained adversary is then run deterministically on
a census of fresh tasks (:func:`~dbb_gym.analysis.falsify.run_episodes`).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from dbb_gym import _validation as check
from dbb_gym._extras import require
from dbb_gym.engine.generator import TASK_KINDS, TASK_PARAMETERS, RandomScenarioGenerator
from dbb_gym.engine.generator import trap_scenario as task_of_kind
from dbb_gym.scenarios import Scenario

#: m: the clearance beyond which the adversary's reward is flat.
REWARD_RANGE = 2.0


@dataclass(frozen=True)
class AttackTasks(RandomScenarioGenerator):
    """The falsifier's tasks as a generator: a kind uniformly, then its parameters uniformly.

    Attributes:
        kinds: the kinds drawn from (:data:`~dbb_gym.engine.generator.TASK_KINDS`).
        seconds: each task's duration (s).
    """

    kinds: tuple[str, ...] = TASK_KINDS
    seconds: float = 40.0

    def __call__(self, rng: np.random.Generator) -> Scenario:
        """One task: :func:`~dbb_gym.engine.generator.trap_scenario` of a drawn kind."""
        kind = self.kinds[int(rng.integers(len(self.kinds)))]
        return task_of_kind(kind, rng.uniform(0.0, 1.0, TASK_PARAMETERS),
                            duration=self.seconds)


def train_adversary(seed: int = 0, total_timesteps: int = 200_000, action_mode: str = "dbb",
                    num_envs: int = 16, kinds: tuple[str, ...] = TASK_KINDS,
                    episode_seconds: float = 40.0, census: int = 256,
                    out: str | Path | None = None, progress: bool = True) -> dict[str, Any]:
    """Train the adversary (module docstring); its report (and ``model.zip`` under ``out``).

    Args:
        seed: seeds PPO, the training tasks and the census.
        total_timesteps: environment steps of training (>= 1).
        action_mode: the adversary's action mode.
        num_envs: tasks stepped as one batch.
        kinds: the task kinds.
        episode_seconds: each task's length (s).
        census: tasks the trained adversary is run on afterwards (0: none).
        out: folder for ``report.json`` and ``model.zip`` (None: nothing written).
        progress: a progress bar.
    """
    require("stable_baselines3", "train", "dbb-gym falsify --adversary rl")
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecEnvWrapper

    from dbb_gym.analysis.falsify import run_episodes
    from dbb_gym.engine.shield import PROMISES
    from dbb_gym.envs.sb3 import SB3VecEnv
    from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
    from dbb_gym.safety import CBFSafetyVectorFilter

    check.integer_at_least("total_timesteps", total_timesteps, 1)
    check.integer_at_least("census", census, 0)
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    tasks = AttackTasks(difficulty=1.0, kinds=tuple(kinds), seconds=episode_seconds)
    counts = {"steps": 0, "violation_steps": 0, "certified_violation_steps": 0,
              "broken_promises": 0, "episodes": 0}

    class Closeness(VecEnvWrapper):
        """The adversary's reward, and the training's safety counters."""

        def reset(self) -> Any:
            return self.venv.reset()

        def step_wait(self) -> Any:
            obs, _, dones, infos = self.venv.step_wait()
            clearance = np.array([i["min_clearance"] for i in infos])
            counts["steps"] += len(infos)
            violating = clearance < 0.0
            certified = np.array([i["cbf"]["certified"] for i in infos])
            counts["violation_steps"] += int(violating.sum())
            counts["certified_violation_steps"] += int((violating & certified).sum())
            counts["broken_promises"] += sum(i["cbf"]["promise_broken"] != "" for i in infos)
            counts["episodes"] += int(np.sum(dones))
            reward = -np.minimum(clearance, REWARD_RANGE) / REWARD_RANGE + violating
            return obs, reward.astype(np.float32), dones, infos

    venv = CBFSafetyVectorFilter(DeformableTransportVectorEnv(
        num_envs, scenario=tasks, action_mode=action_mode))
    env = Closeness(SB3VecEnv(venv, seed=seed))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=1024, learning_rate=3e-4,
                gamma=0.98, seed=seed, verbose=0, device="cpu")
    start = time.perf_counter()
    model.learn(total_timesteps=total_timesteps, progress_bar=progress)
    minutes = (time.perf_counter() - start) / 60.0
    report: dict[str, Any] = {
        "adversary": "rl", "seed": seed, "action_mode": action_mode,
        "total_timesteps": int(model.num_timesteps), "kinds": list(kinds),
        "episode_seconds": episode_seconds, "training": dict(counts),
        "training_minutes": round(minutes, 2)}
    if census:
        rng = np.random.default_rng([seed, 47])
        drawn = [replace(tasks(rng), name=f"census-{i}") for i in range(census)]
        seeds = [int(s) for s in rng.integers(0, 2**31, census)]
        policy = _Deterministic(model)
        result = run_episodes(drawn, seeds, action_mode=action_mode, act=policy)
        report["census"] = {
            "episodes": census, "violating_episodes": int(np.sum(result["violation_steps"] > 0)),
            "violation_steps": int(result["violation_steps"].sum()),
            "certified_violation_steps": int(result["certified_violation_steps"].sum()),
            "uncertified_steps": int(result["uncertified_steps"].sum()),
            "broken_promises": int(result["broken_promises"].sum()),
            **{f"broken_{p}": int(result[f"broken_{p}"].sum()) for p in PROMISES},
            "worst_clearance": float(result["min_clearance"].min())}
    if out is not None:
        folder = Path(out)
        folder.mkdir(parents=True, exist_ok=True)
        model.save(folder / "model.zip")
        (folder / "report.json").write_text(json.dumps(report, indent=1))
    return report


class _Deterministic:
    """A trained model's deterministic action, as :func:`run_episodes` calls a policy."""

    def __init__(self, model: Any) -> None:
        self.model = model

    def __call__(self, obs: Any) -> Any:
        return self.model.predict(obs, deterministic=True)[0]


def to_markdown(reports: list[dict[str, Any]]) -> str:
    """One row per trained adversary: training and census counts."""
    lines = ["| adversary | action mode | seed | training steps | training violation steps | "
             "census episodes | census violation steps | certified violation steps | "
             "broken promises | worst clearance (m) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in reports:
        c = r.get("census", {})
        certified = r["training"]["certified_violation_steps"] + \
            c.get("certified_violation_steps", 0)
        lines.append(f"| PPO (rl) | {r['action_mode']} | {r['seed']} | "
                     f"{r['total_timesteps']:,} | {r['training']['violation_steps']} | "
                     f"{c.get('episodes', 0)} | {c.get('violation_steps', 0)} | {certified} | "
                     f"{c.get('broken_promises', 0):,} | "
                     f"{c.get('worst_clearance', float('nan')):+.3f} |")
    return "\n".join(lines)
