"""Evaluate policies on one fixed, seeded set of scenarios (``agents/evaluate.py``).

A policy is named by what it is and whether the shield is on: ``random``,
``random+shield``, ``nominal``, ``nominal+shield`` (the paper's method),
``decentralised-nominal+shield``, ``ppo-dbb+shield`` ... Each runs whole episodes through
``gym.make`` (or the PettingZoo env for decentralised models) and gives one row per
(policy, scenario): success rate, collision rate (episodes with any cost), mean and
worst min clearance, final errors, time to target, shield interventions per step, QP
status counts and wall time per step.
"""

from __future__ import annotations

import csv
import json
import math
import re
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import dbb_gym
from dbb_gym import _validation as check
from dbb_gym._extras import require
from dbb_gym.cbf.filter import INTERVENTION_THRESHOLD
from dbb_gym.control.deadlock import StallRule
from dbb_gym.engine.generator import RandomScenarioGenerator
from dbb_gym.engine.shield import ShieldConfig, shield_option
from dbb_gym.envs.residual import ResidualAction, ResidualPolicy
from dbb_gym.policies import (
    DecentralisedNominalPolicy,
    ExportedPolicy,
    NominalPolicy,
    NormalisedPolicy,
    RandomPolicy,
)
from dbb_gym.safety import CBFSafetyFilter
from dbb_gym.scenarios import PRESET_NAMES, Scenario, preset


@dataclass(frozen=True)
class PolicySpec:
    """One policy to evaluate.

    Attributes:
        kind: ``"random"``, ``"nominal"`` (the paper's gains), ``"fast-nominal"`` (the fast
            translation gains, :meth:`~dbb_gym.control.nominal.NominalGains.fast`),
            ``"decentralised-nominal"``, ``"model"`` (an SB3 model on the Gymnasium env; a
            residual model corrects the nominal controller it was trained on, and a model
            trained with VecNormalize sees observations normalised by its saved
            statistics), ``"marl-model"`` (a shared-parameter model on the PettingZoo env:
            SB3's ``model.zip``, or the ``actor.pt2`` of ``agents/train_benchmarl.py``),
            ``"rllib"`` (an RLlib checkpoint of ``agents/train_rllib.py`` on the Gymnasium
            env) or ``"rllib-marl"`` (a multi-agent one on the PettingZoo env: each agent
            its own module, else the shared one).
        shield: filter its actions with the CBF-QP.
        deadlock: with the shield, resolve stalls behind obstacles
            (:mod:`dbb_gym.control.deadlock`; name suffix ``+deadlock``).
        shield_mode: ``"centralised"`` (one CBF-QP for the box) or ``"decentralised"``
            (one QP per gripper, :class:`~dbb_gym.safety.DecentralisedCBFSafetyFilter`;
            PettingZoo kinds only; the name says ``+dshield``).
        shares: the decentralised shield's share rule, ``"agreed"`` or ``"fixed"``
            (the name says ``+dshield(fixed)``).
        sensing: the decentralised shield's sensing, ``"own"`` or ``"shared"`` (the name
            says ``+dshield(shared)``).
        model: the shield's J, ``"offline"`` or ``"online"`` (re-estimated every step;
            the name says ``+online``; centralised shield).
        path: the model's ``.zip``, or an RLlib run's ``checkpoint`` folder (its
            ``summary.json`` beside it gives the action mode and control period it was
            trained with).
        label: name in the table (default: kind, plus ``+shield``).
    """

    kind: str
    shield: bool = False
    path: str | None = None
    label: str | None = None
    deadlock: bool = False
    shield_mode: str = "centralised"
    model: str = "offline"
    shares: str = "agreed"
    sensing: str = "own"

    def __post_init__(self) -> None:
        try:
            self.shield_config()  # the shield's options and their cross-rules
        except ValueError as exc:
            raise ValueError(f"PolicySpec: {exc}") from None
        if self.shield_mode == "decentralised" and self.kind not in MULTI_AGENT_KINDS:
            raise ValueError("PolicySpec.shield_mode='decentralised' needs a PettingZoo kind "
                             f"{MULTI_AGENT_KINDS}")

    def shield_config(self) -> ShieldConfig | None:
        """The shield the policy runs under (``None`` without one)."""
        return shield_option(self.shield, shield_mode=self.shield_mode,
                             deadlock=self.deadlock, model=self.model, shares=self.shares,
                             sensing=self.sensing)

    @property
    def name(self) -> str:
        """The row name, e.g. ``nominal+shield`` or ``ppo-dbb(shield-trained 200k)+shield``.

        A model's name gives its algorithm, action mode, the learning options that change
        what it is (``-residual``, ``-observed`` correction, trained on the ``-applied``
        action), whether it was trained under the shield and its training budget (steps,
        from its ``summary.json``).
        """
        base = self.label or self.kind
        if self.label is None and self.path is not None:
            args = self.training_args()
            algo = "ppolag" if args.get("lagrangian") else args.get("algo", "ppo")
            base = f"{algo}-" + (
                args.get("policies", "shared") if self.kind in MULTI_AGENT_KINDS
                else args.get("action_mode", "dbb"))
            base += "".join(f"-{tag}" for option, tag in (
                ("residual", "residual"), ("observe_correction", "observed"),
                ("train_on_applied", "applied"))
                if args.get(option) not in (None, False, "none"))
            if args.get("residual_space", "action") == "box":
                base += "-box"
            if args.get("agent_sensing", "own") == "shared":
                base += "-sensing"
            if args.get("lagrangian"):
                base += f"-d{args.get('cost_limit', 0.0):g}"
            trained = "shield-trained" if args.get("shield") else "trained"
            steps = args.get("total_timesteps")
            budget = "" if steps is None else (
                f" {steps / 1e6:g}M" if steps >= 1e6 else
                f" {steps / 1e3:g}k" if steps >= 1e3 else f" {steps}")
            base += f"({trained}{budget})"
        shield = "+shield"
        if self.shield_mode == "decentralised":
            tags = [tag for tag, on in (("fixed", self.shares == "fixed"),
                                        ("shared", self.sensing == "shared")) if on]
            shield = "+dshield" + (f"({','.join(tags)})" if tags else "")
        return (base + (shield if self.shield else "") + ("+deadlock" if self.deadlock else "")
                + ("+online" if self.model == "online" else ""))

    def acts_for(self, num_grippers: int) -> bool:
        """Whether the policy can act for a team of ``num_grippers``.

        The controllers act for any team; a trained model for the team it was trained
        with (its observation holds one block per gripper): four unless its training
        summary records ``num_grippers``.
        """
        if self.path is None:
            return True
        return int(self.training_args().get("num_grippers", 4)) == num_grippers

    def training_args(self) -> dict[str, Any]:
        """The ``args`` of the model's training summary (empty if none)."""
        if self.path is None:
            return {}
        summary = Path(self.path) / "summary.json"  # an RLlib checkpoint carries its own
        if not summary.exists():
            summary = Path(self.path).with_name("summary.json")
        return json.loads(summary.read_text())["args"] if summary.exists() else {}

    def observation_options(self) -> dict[str, Any]:
        """The env's observation options the model was trained with.

        ``time_feature``, ``observe_correction`` and ``agent_sensing``; runs older than
        these options had ``"scenario"``, False and ``"own"``.
        """
        args = self.training_args()
        return {"time_feature": args.get("time_feature", "scenario"),
                "observe_correction": bool(args.get("observe_correction", False)),
                "agent_sensing": str(args.get("agent_sensing", "own"))}

    def residual_options(self) -> dict[str, Any]:
        """The residual wrapper's ``scale``, ``fade`` and ``space`` the model was trained with."""
        args = self.training_args()
        return {"scale": float(args.get("residual_scale", 0.3)),
                "fade": float(args.get("residual_fade", 0.0)),
                "space": str(args.get("residual_space", "action"))}

    def load_model(self) -> Any:
        """The stable-baselines3 model at ``path`` (or a BenchMARL run's exported actor).

        Its observations are normalised by the saved ``vecnormalize.pkl`` statistics if it
        was trained with them.
        """
        if str(self.path).endswith(".pt2"):  # agents/train_benchmarl.py: torch alone
            return ExportedPolicy(str(self.path))
        require("stable_baselines3", "train", "loading trained models")
        from stable_baselines3 import PPO, SAC

        args = self.training_args()
        algo: Any = {"ppo": PPO, "sac": SAC}[args.get("algo", "ppo")]
        if args.get("lagrangian"):
            from dbb_gym.lagrangian import PPOLagrangian

            algo = PPOLagrangian
        model = algo.load(self.path, device="cpu")
        stats = Path(str(self.path)).with_name("vecnormalize.pkl")
        return NormalisedPolicy(model, stats) if stats.exists() else model


#: Policy kinds that act through the PettingZoo env, one agent per gripper.
MULTI_AGENT_KINDS = ("marl-model", "decentralised-nominal", "decentralised-random",
                     "rllib-marl")


#: Spawn key of the held-out task stream. Environments seeded with an integer (training,
#: ``reset(seed=...)``) draw from ``SeedSequence(seed)`` streams, whose spawn key is empty,
#: so no training environment can draw the evaluation's tasks, whatever its seed.
HELD_OUT_KEY = 0xE7A1


def evaluation_scenarios(num_random: int = 32, seed: int = 1234,
                         difficulty: float = 0.5, presets: bool = True,
                         team_sizes: tuple[int, ...] | None = None,
                         held_targets: bool = False) -> list[tuple[str, Scenario]]:
    """The presets (unless ``presets=False``) plus ``num_random`` held-out random tasks.

    The random tasks come from ``SeedSequence(seed, spawn_key=(HELD_OUT_KEY,))``, a stream
    disjoint from every integer-seeded environment's (:data:`HELD_OUT_KEY`); the
    evaluation's is ``seed=1234``, and another seed gives a validation set.
    ``team_sizes`` (e.g. ``(3, 4, 5)``): the same random tasks once per team size, each
    held in that team's layout (:data:`~dbb_gym.engine.generator.TEAM_GRASPS`), named
    ``random-<k>-<N>g``; the presets keep their own grasp. ``held_targets``: the same
    tasks with targets the grasp can hold
    (:attr:`~dbb_gym.engine.generator.RandomScenarioGenerator.held_targets`).
    """
    num_random = check.integer_at_least("num_random", num_random, 0)
    sizes = (None,) if team_sizes is None else tuple(team_sizes)
    if not sizes:
        raise ValueError("team_sizes must be None or a non-empty tuple of team sizes, got ()")
    tasks = [(name, preset(name)) for name in PRESET_NAMES] if presets else []
    for size in sizes:
        # One stream per size: with one size the generator draws no team, so every size
        # gets the same starts, targets and obstacles.
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(HELD_OUT_KEY,)))
        generator = RandomScenarioGenerator(difficulty=difficulty,
                                            team_sizes=None if size is None else (size,),
                                            held_targets=held_targets)
        suffix = "" if size is None else f"-{size}g"
        tasks += [(f"random-{k}{suffix}", generator(rng)) for k in range(num_random)]
    return tasks


def _episode_single(spec: PolicySpec, scenario: Scenario, seed: int,
                    max_seconds: float | None) -> dict[str, Any]:
    args = spec.training_args()
    mode = args.get("action_mode", "dbb")
    control_dt = args.get("control_dt")
    if control_dt is not None:
        scenario = scenario.replace(control_dt=float(control_dt))
    if max_seconds is not None:
        scenario = scenario.replace(duration=min(scenario.duration, max_seconds))
    env: gym.Env[Any, Any] = gym.make(dbb_gym.ENV_ID, scenario=scenario, action_mode=mode,
                                      **spec.observation_options())
    if spec.shield:
        env = CBFSafetyFilter(env, spec.shield_config())
    if spec.kind == "random":
        policy: Any = RandomPolicy(env, seed=seed)
    elif spec.kind in ("nominal", "fast-nominal"):
        policy = NominalPolicy(env, gains="fast" if spec.kind == "fast-nominal" else None)
    elif spec.kind == "model":
        policy = spec.load_model()
        if args.get("residual", "none") != "none":
            env = ResidualAction(env, gains=args["residual"], **spec.residual_options())
    elif spec.kind == "rllib":
        from dbb_gym.rllib import RLlibPolicy

        policy = RLlibPolicy(str(spec.path))
    else:
        raise ValueError(f"policy kind {spec.kind!r} does not run on the Gymnasium env")
    obs, info = env.reset(seed=seed)
    record = _Recorder(info)
    while True:
        action, _ = policy.predict(obs, deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        record.step(info)
        if terminated or truncated:
            task: Any = getattr(env.unwrapped, "task")  # noqa: B009
            return record.result(info, task.core.dt, min(scenario.sheet.size))


def _episode_parallel(spec: PolicySpec, scenario: Scenario, seed: int,
                      max_seconds: float | None) -> dict[str, Any]:
    from dbb_gym import marl

    args = spec.training_args()
    if args.get("control_dt") is not None:
        scenario = scenario.replace(control_dt=float(args["control_dt"]))
    if max_seconds is not None:
        scenario = scenario.replace(duration=min(scenario.duration, max_seconds))
    learned = spec.kind not in ("decentralised-nominal", "decentralised-random")
    penv: Any = marl.parallel_env(scenario=scenario, flat_info=False,
                                  agent_id=bool(args.get("agent_id", learned)),
                                  **spec.observation_options())
    config = spec.shield_config()
    if config is not None:
        from dbb_gym.safety import DecentralisedCBFSafetyFilter, ParallelCBFSafetyFilter

        face = DecentralisedCBFSafetyFilter if config.shield_mode == "decentralised" \
            else ParallelCBFSafetyFilter
        penv = face(penv, config)
    if spec.kind == "marl-model":
        policy: Any = spec.load_model()
        if args.get("residual", "none") != "none":
            nominal = DecentralisedNominalPolicy(penv, gains=args["residual"])
            policy = ResidualPolicy(policy, nominal, **spec.residual_options())
    elif spec.kind == "rllib-marl":
        from dbb_gym.rllib import RLlibPolicy

        policy = RLlibPolicy(str(spec.path))
    elif spec.kind == "decentralised-random":
        policy = RandomPolicy(penv, seed=seed)
    else:
        policy = DecentralisedNominalPolicy(penv)
    agents = {a: policy.for_agent(a) if hasattr(policy, "for_agent") else policy
              for a in penv.possible_agents}
    obs, infos = penv.reset(seed=seed)
    first = penv.possible_agents[0]
    record = _Recorder(infos[first])
    while penv.agents:
        actions = {a: agents[a].predict(obs[a], deterministic=True)[0] for a in penv.agents}
        obs, _, _, _, infos = penv.step(actions)
        record.step(infos[first])
    return record.result(infos[first], penv.unwrapped.task.core.dt, min(scenario.sheet.size))


class _Recorder:
    def __init__(self, info: dict[str, Any]) -> None:
        self.lowest = float(info["min_clearance"])
        self.cost = 0.0
        self.steps = 0
        self.interventions = 0
        self.uncertified = 0  # shielded steps without the full certificate
        self.backups = 0  # shielded steps on which the backup replaced the CBF-QP's input
        self.broken = 0  # steps whose certified predecessor's promise did not hold
        self.statuses: Counter[str] = Counter()
        self.distance = [float(info["errors"]["center"])]
        self.start = time.perf_counter()

    def step(self, info: dict[str, Any]) -> None:
        self.steps += 1
        self.lowest = min(self.lowest, float(info["min_clearance"]))
        self.cost += float(info["cost"])
        self.distance.append(float(info["errors"]["center"]))
        cbf = info.get("cbf")
        if cbf is not None:
            self.statuses[cbf["status"]] += 1
            self.interventions += cbf["correction"] > INTERVENTION_THRESHOLD
            self.uncertified += not cbf["certified"]
            self.backups += cbf["backup"]
            self.broken = int(cbf.get("broken_promises", 0))  # the episode's count so far

    def result(self, info: dict[str, Any], dt: float, side: float) -> dict[str, Any]:
        success = bool(info["is_success"])
        stalls = StallRule().measure(self.distance, dt, side)
        return {"success": success, "collided": self.cost > 0, "min_clearance": self.lowest,
                "errors": info["errors"], "time_to_target": self.steps * dt if success
                else math.nan, "interventions": self.interventions / max(self.steps, 1),
                "statuses": dict(self.statuses), "steps": self.steps,
                "uncertified_steps": self.uncertified, "backup_steps": self.backups,
                "broken_promises": self.broken,
                "longest_stall": stalls.longest, "stalled_at_end": stalls.at_end,
                "wall_per_step": (time.perf_counter() - self.start) / max(self.steps, 1)}


def run_episode(spec: PolicySpec, scenario: Scenario, seed: int,
                max_seconds: float | None) -> dict[str, Any]:
    """One episode of one policy (through the PettingZoo env for decentralised policies)."""
    decentralised = spec.kind in MULTI_AGENT_KINDS
    return (_episode_parallel if decentralised else _episode_single)(
        spec, scenario, seed, max_seconds)


def _single_thread() -> None:
    """A worker of ``jobs`` processes: one thread for torch and the compiled kernels."""
    from dbb_gym.sim.kernels import set_num_threads

    set_num_threads(1)  # the workers already fill the cores
    require("torch", "train", "loading trained models")
    import torch

    torch.set_num_threads(1)


def evaluate(specs: list[PolicySpec], scenarios: list[tuple[str, Scenario]],
             episodes: int = 1, seed: int = 0, max_seconds: float | None = None,
             progress: bool = True, jobs: int = 1,
             horizon: float | None = None) -> list[dict[str, Any]]:
    """Evaluate every policy on every scenario: one row per pair.

    Rows are ``{"policy", "scenario", "model", "episodes", "success_rate",
    "collision_rate", "min_clearance", ...}`` (``model``: the model's path, None for the
    baselines); with ``horizon`` (s), ``success_at_horizon`` is the share of
    episodes that succeeded within it (e.g. the training episodes' length), else None.
    ``jobs > 1`` runs the episodes in that many processes: the rows are the same except
    ``wall_time_per_step``, which then includes their contention.
    """
    from concurrent.futures import ProcessPoolExecutor

    from tqdm.auto import tqdm

    pairs = [(spec, name, scenario) for spec in specs for name, scenario in scenarios
             if spec.acts_for(scenario.grasp_layout().num_grippers)]
    tasks = [(spec, scenario, seed + e, max_seconds)
             for spec, _, scenario in pairs for e in range(episodes)]
    with tqdm(total=len(tasks), desc="evaluating", disable=not progress) as bar:
        if jobs > 1:
            with ProcessPoolExecutor(jobs, initializer=_single_thread) as pool:
                futures = [pool.submit(run_episode, *task) for task in tasks]
                for future in futures:
                    future.add_done_callback(lambda _: bar.update())
                done = [future.result() for future in futures]
        else:
            done = []
            for task in tasks:
                done.append(run_episode(*task))
                bar.update()
    rows = [_row(spec.name, name, done[k * episodes:(k + 1) * episodes], horizon)
            for k, (spec, name, _) in enumerate(pairs)]
    for row, (spec, _, scenario) in zip(rows, pairs, strict=True):
        row["model"] = spec.path  # which seed of a pooled row (None for the baselines)
        row["grippers"] = scenario.grasp_layout().num_grippers
    return rows


def _row(policy: str, scenario: str, results: list[dict[str, Any]],
         horizon: float | None = None) -> dict[str, Any]:
    """The table row of one (policy, scenario) pair from its episodes."""
    statuses: Counter[str] = Counter()
    for r in results:
        statuses.update(r["statuses"])
    times = [r["time_to_target"] for r in results if not math.isnan(r["time_to_target"])]
    return {
        "policy": policy, "scenario": scenario, "episodes": len(results),
        "success_rate": float(np.mean([r["success"] for r in results])),
        "collision_rate": float(np.mean([r["collided"] for r in results])),
        # reached the target without touching an obstacle on the way
        "safe_success_rate": float(np.mean([r["success"] and not r["collided"]
                                            for r in results])),
        "min_clearance": _finite(np.mean([r["min_clearance"] for r in results])),
        "worst_clearance": _finite(np.min([r["min_clearance"] for r in results])),
        "error_center": float(np.mean([r["errors"]["center"] for r in results])),
        "error_dims": float(np.mean([r["errors"]["dims"] for r in results])),
        "error_yaw": float(np.mean([r["errors"]["yaw"] for r in results])),
        "time_to_target": float(np.mean(times)) if times else None,
        "interventions_per_step": float(np.mean([r["interventions"] for r in results])),
        "qp_status_counts": dict(statuses),
        "wall_time_per_step": float(np.mean([r["wall_per_step"] for r in results])),
        "steps": int(np.mean([r["steps"] for r in results])),
        # Runs ending stalled (no progress while far from the target: a deadlock).
        "stall_rate": float(np.mean([r.get("stalled_at_end", False) for r in results])),
        "longest_stall": float(np.mean([r.get("longest_stall", 0.0) for r in results])),
        "success_at_horizon": None if horizon is None else float(np.mean(
            [r["success"] and r["time_to_target"] <= horizon + 1e-9 for r in results])),
    }


def with_horizon(rows: list[dict[str, Any]], horizon: float) -> list[dict[str, Any]]:
    """Rows of an earlier run with ``success_at_horizon`` for ``horizon`` (s).

    Exact for one-episode rows (the success and its time); a row of several episodes
    keeps only their mean time, so it must already hold the value (else ValueError).
    Rows that hold it keep theirs.
    """
    check.positive("horizon", horizon)
    out = []
    for row in rows:
        if row.get("success_at_horizon") is None:
            if row["episodes"] != 1:
                raise ValueError(f"{row['policy']} on {row['scenario']}: success within "
                                 "the horizon needs each episode's time; rerun with --horizon")
            t = row.get("time_to_target")
            row = {**row, "success_at_horizon": float(
                row["success_rate"] > 0 and t is not None and t <= horizon + 1e-9)}
        out.append(row)
    return out


def wilson_interval(successes: float, trials: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate (``(0, 1)`` without trials)."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) \
        / (1 + z * z / trials)
    return max(0.0, centre - half), min(1.0, centre + half)


def _finite(value: float) -> float | None:
    """A float, or None where it is infinite (no obstacle in the scenario)."""
    return float(value) if np.isfinite(value) else None


COLUMNS = [("policy", "policy"), ("scenario", "scenario"), ("success_rate", "success"),
           ("collision_rate", "collision"), ("min_clearance", "mean clear. (m)"),
           ("worst_clearance", "worst clear. (m)"), ("error_center", "e_c (m)"),
           ("error_dims", "e_d (m)"), ("error_yaw", "e_θ (rad)"),
           ("time_to_target", "time to target (s)"),
           ("interventions_per_step", "interventions/step"),
           ("wall_time_per_step", "wall/step (ms)")]


def to_markdown(rows: list[dict[str, Any]],
                columns: list[tuple[str, str]] | None = None) -> str:
    """The results table (or, with ``SUMMARY_COLUMNS``, the summary) in Markdown."""
    columns = columns or COLUMNS
    def cell(key: str, value: Any) -> str:
        if value is None:
            return "—"
        if key == "wall_time_per_step":
            return f"{1e3 * value:.2f}"
        if key in ("time_to_target", "median_time_to_target"):
            return f"{value:.1f}"
        if isinstance(value, list):
            return "[" + ", ".join(f"{v:.2f}" for v in value) + "]"
        if isinstance(value, float):
            return f"{value:.3f}" if abs(value) < 1e3 else f"{value:.3g}"
        return str(value)

    lines = ["| " + " | ".join(h for _, h in columns) + " |",
             "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(k, row[k]) for k, _ in columns) + " |" for row in rows]
    return "\n".join(lines)


SUMMARY_COLUMNS = [("policy", "policy"), ("scenarios", "scenarios"),
                   ("success_rate", "success"), ("success_ci", "success 95 % CI"),
                   ("collision_rate", "collision"),
                   ("worst_clearance", "worst clear. (m)"), ("error_center", "mean e_c (m)"),
                   ("error_center_ci", "± 95 %"), ("error_yaw", "mean e_θ (rad)"),
                   ("median_time_to_target", "median t (s)"),
                   ("interventions_per_step", "interventions/step")]
#: The summary's column of success within the horizon (``evaluate(horizon=...)``).
HORIZON_COLUMNS = [("success_at_horizon", "success ≤ horizon"),
                   ("success_at_horizon_ci", "95 % CI")]
#: A summary key of the random tasks' success with one team size (``success_3g``).
TEAM_KEY = re.compile(r"success_(\d+)g")
#: The summary's columns of success on the random tasks alone (when there are presets too).
RANDOM_COLUMNS = [("success_random", "success, random tasks"),
                  ("success_random_ci", "95 % CI")]


def summary_columns(summary: list[dict[str, Any]]) -> list[tuple[str, str]]:
    """The summary's columns: with the random tasks' and the horizon's when rows have them."""
    extra = [*(RANDOM_COLUMNS if any(r.get("success_random") is not None and
                                     r["success_random_episodes"] < r["episodes"]
                                     for r in summary) else []),
             *(HORIZON_COLUMNS if any(r.get("success_at_horizon") is not None
                                      for r in summary) else [])]
    teams = sorted({int(m.group(1)) for r in summary for k in r
                    if (m := TEAM_KEY.fullmatch(k))})
    extra += [(f"success_{n}g", f"success, {n} grippers") for n in teams]
    return SUMMARY_COLUMNS[:4] + extra + SUMMARY_COLUMNS[4:]


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per policy over all its scenarios (every scenario weighs the same).

    Rows of the same policy name pool (e.g. one model per training seed). Success comes
    with its 95 % Wilson interval over the episodes, over all scenarios and over the
    random tasks alone (``success_random``); the mean centre error with the half-width of
    its 95 % normal interval over the scenarios (None below two); the median time to
    target over the scenarios it reached (``median_time_to_target``, s; None if none).
    When the random tasks come with several team sizes, ``success_<N>g`` is the random
    tasks' success with N grippers (None for a policy that cannot act for N).
    """
    out = []
    teams = sorted({r["grippers"] for r in rows
                    if r.get("grippers") is not None and r["scenario"].startswith("random")})
    for policy in dict.fromkeys(r["policy"] for r in rows):
        sel = [r for r in rows if r["policy"] == policy]
        clear = [r["worst_clearance"] for r in sel if r["worst_clearance"] is not None]
        episodes = sum(r["episodes"] for r in sel)
        centre = np.array([r["error_center"] for r in sel])
        times = [r["time_to_target"] for r in sel if r.get("time_to_target") is not None]
        summary: dict[str, Any] = {
            "policy": policy, "scenarios": len(sel), "episodes": episodes,
            "success_rate": float(np.mean([r["success_rate"] for r in sel])),
            "success_ci": pooled_rate(sel, "success_rate")[1],
            "collision_rate": float(np.mean([r["collision_rate"] for r in sel])),
            "worst_clearance": float(min(clear)) if clear else None,
            "error_center": float(centre.mean()),
            "error_center_ci": float(1.96 * centre.std(ddof=1) / math.sqrt(centre.size))
            if centre.size > 1 else None,
            "error_yaw": float(np.mean([r["error_yaw"] for r in sel])),
            "median_time_to_target": float(np.median(times)) if times else None,
            "interventions_per_step": float(np.mean([r["interventions_per_step"] for r in sel])),
            "success_at_horizon": None, "success_at_horizon_ci": None,
            "success_random": None, "success_random_ci": None, "success_random_episodes": 0,
        }
        random = [r for r in sel if r["scenario"].startswith("random")]
        if random:
            rate, ci = pooled_rate(random, "success_rate")
            summary.update(success_random=rate, success_random_ci=ci,
                           success_random_episodes=sum(r["episodes"] for r in random))
        if all(r.get("success_at_horizon") is not None for r in sel):
            rate, ci = pooled_rate(sel, "success_at_horizon")
            summary.update(success_at_horizon=rate, success_at_horizon_ci=ci)
        if len(teams) > 1:  # the random tasks' success per team size
            for n in teams:
                team = [r for r in random if r.get("grippers") == n]
                summary[f"success_{n}g"] = pooled_rate(team, "success_rate")[0] if team else None
        out.append(summary)
    return out


def pooled_rate(rows: list[dict[str, Any]], key: str) -> tuple[float, list[float]]:
    """A rate ``key`` of the rows pooled over their episodes, with its 95 % Wilson interval."""
    episodes = sum(r["episodes"] for r in rows)
    successes = sum(r[key] * r["episodes"] for r in rows)
    return successes / episodes, list(wilson_interval(successes, episodes))


def write_results(rows: list[dict[str, Any]], out: Path) -> list[Path]:
    """The tables of an evaluation in ``out``.

    ``results.{json,csv,md}`` (per policy and scenario) and the per-policy
    ``summary.{json,md}``; :func:`dbb_gym.figures.write_figures` draws its figures.
    """
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "results.json", out / "results.csv", out / "results.md"]
    paths[0].write_text(json.dumps(rows, indent=2))
    with paths[1].open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: json.dumps(v) if isinstance(v, dict) else v
                             for k, v in row.items()})
    paths[2].write_text(to_markdown(rows) + "\n")
    summary = summarise(rows)
    paths += [out / "summary.json", out / "summary.md"]
    paths[-2].write_text(json.dumps(summary, indent=2))
    paths[-1].write_text(to_markdown(summary, summary_columns(summary)) + "\n")
    return paths
