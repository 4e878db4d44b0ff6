"""``dbb-gym falsify``: a seeded search for tasks on which the shield leaks.

A cross-entropy search over the trap tasks of :func:`~dbb_gym.engine.generator.
trap_scenario` (the trap's placement, sizes and speeds, the route's heading and length, the
start yaw, the target; :data:`~dbb_gym.engine.generator.TASK_PARAMETERS` numbers in
[0, 1]) and the trap kind, climbing towards the smallest clearance a policy reaches under
the shield:

1. each generation draws ``population`` candidates: a kind from a categorical
   distribution, its parameters from a Gaussian of that kind (clipped to [0, 1]);
2. all of them run at once, one sub-environment each, in one shielded vector env, for one
   episode of ``episode_seconds``; a candidate's score is the least ``min_clearance`` of
   its episode (negative: a mesh node inside an obstacle);
3. the best ``elite`` share refits each kind's Gaussian (mean and spread) and the kinds'
   probabilities (mixed with a uniform floor, so that no kind is given up).

Every violating episode is saved as a scenario JSON that
:func:`~dbb_gym.scenarios.load_scenario` reads, with a line in ``cases.json`` (its policy,
action mode, seed, clearance); :func:`replay` runs it again alone and returns the same
clearance, bit for bit on the machine that found it (each candidate's policy draws from
its own generator, so a sub-environment's episode does not depend on the others).

Policies (:data:`FALSIFY_POLICIES`): ``"seeking"`` (:class:`~dbb_gym.policies.
ObstacleSeekingPolicy`), ``"pumping"`` (:class:`~dbb_gym.policies.PumpingPolicy`: the
sheet's sag pumped by an obstacle), ``"random"`` (uniform actions), ``"fast-nominal"`` (the
nominal controller with the fast translation gains) and ``"model"`` (an SB3 model's ``.zip``,
``model_path``; the batch's forward pass makes its replay equal within rounding, not bit
for bit).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from dbb_gym import _validation as check
from dbb_gym.engine.generator import TASK_PARAMETERS, TRAP_KINDS, trap_scenario
from dbb_gym.scenarios import load_scenario

FALSIFY_POLICIES = ("seeking", "pumping", "random", "fast-nominal", "model")
#: ``"cem"``: the cross-entropy search; ``"uniform"``: every candidate drawn as the
#: generator draws traps at difficulty 1 (parameters uniform, the kinds in turn), a census.
SEARCH_METHODS = ("cem", "uniform")
_KIND_FLOOR = 0.2  # share of the kinds' probabilities kept uniform
_SPREAD_MIN = 0.02  # least standard deviation of a parameter (of [0, 1])


def _episode_seed(seed: int, generation: int, index: int) -> int:
    """The candidate's seed: its sub-environment's reset and its policy's draws."""
    return int(np.random.SeedSequence((seed, generation, index)).generate_state(1)[0])


def _policy(policy: str, env: Any, seeds: list[int], model_path: str | None) -> Any:
    from dbb_gym.policies import ADVERSARIES, NominalPolicy, RandomPolicy

    rows = [s + 1 for s in seeds]  # each candidate's own draws, whatever shares its batch
    if policy in ADVERSARIES or policy == "random":
        drawn = ADVERSARIES.get(policy, RandomPolicy)(env, seed=rows)
        return lambda obs: drawn.predict(obs)[0]
    if policy == "fast-nominal":
        nominal = NominalPolicy(env, gains="fast")
        return lambda obs: nominal.predict(obs)[0]
    from dbb_gym.evaluation import PolicySpec

    model = PolicySpec("model", path=model_path).load_model()
    return lambda obs: model.predict(obs, deterministic=True)[0]


def _model_env_options(model_path: str | None) -> tuple[dict[str, Any], dict[str, Any]]:
    """A model's training options: the env's arguments and the residual's (if any)."""
    if model_path is None:
        return {}, {}
    from dbb_gym.evaluation import PolicySpec

    spec = PolicySpec("model", path=model_path)
    args = spec.training_args()
    env_args = {"action_mode": args.get("action_mode", "dbb"), **spec.observation_options()}
    if args.get("control_dt") is not None:
        env_args["control_dt"] = float(args["control_dt"])
    residual = {}
    if args.get("residual", "none") != "none":
        residual = {"gains": args["residual"], **spec.residual_options()}
    return env_args, residual


def run_episodes(scenarios: list[Any], seeds: list[int], policy: str = "seeking",
                 action_mode: str = "dbb", model_path: str | None = None,
                 shield: bool = True, shield_model: str = "offline"
                 ) -> dict[str, NDArray[Any]]:
    """One episode of each scenario, side by side in one (shielded) vector env.

    Returns ``(B,)`` arrays: ``min_clearance`` (m), ``violation_steps`` and
    ``uncertified_steps`` (shielded steps without the full certificate).
    """
    from dbb_gym.envs.residual import ResidualVectorAction
    from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
    from dbb_gym.safety import CBFSafetyVectorFilter

    b = len(scenarios)
    env_args, residual = _model_env_options(model_path if policy == "model" else None)
    env_args.setdefault("action_mode", action_mode)
    env: Any = DeformableTransportVectorEnv(num_envs=b, scenario=scenarios[0], **env_args)
    if shield:
        env = CBFSafetyVectorFilter(env, model=shield_model)
    if residual:
        env = ResidualVectorAction(env, **residual)
    act = _policy(policy, env, seeds, model_path)
    obs, _ = env.reset(seed=seeds, options={"scenarios": list(scenarios)})
    clearance = np.full(b, np.inf)
    violations = np.zeros(b, np.int64)
    uncertified = np.zeros(b, np.int64)
    running = np.ones(b, bool)
    steps = max(int(np.ceil(sc.duration / env.unwrapped.task.core.dt)) for sc in scenarios)
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(np.asarray(act(obs), np.float32))
        c = np.where(running, info["min_clearance"], np.inf)
        clearance = np.minimum(clearance, c)
        violations += running & (c < 0.0)
        if shield:
            uncertified += running & ~info["cbf"]["certified"]
        running &= ~(terminated | truncated)
        if not running.any():
            break
    env.close()
    return {"min_clearance": clearance, "violation_steps": violations,
            "uncertified_steps": uncertified}


def falsify(policy: str = "seeking", action_mode: str = "dbb", generations: int = 8,
            population: int = 32, elite: float = 0.25, seed: int = 0,
            episode_seconds: float = 60.0, kinds: tuple[str, ...] = TRAP_KINDS,
            model_path: str | None = None, out: str | Path | None = None,
            progress: bool = True, shield: bool = True, method: str = "cem",
            shield_model: str = "offline") -> dict[str, Any]:
    """The cross-entropy search of the module docstring.

    Args:
        policy: one of :data:`FALSIFY_POLICIES`.
        action_mode: ``"dbb"`` or ``"grippers"``.
        generations: the search's generations (episodes = generations x population).
        population: the candidates of each generation.
        elite: the share of each generation that refits the search distribution.
        seed: seeds the search and every episode.
        episode_seconds: each episode's length (s).
        kinds: the trap kinds searched.
        model_path: the SB3 ``.zip`` of ``policy="model"``.
        out: folder for ``report.json``, ``cases.json`` and one scenario JSON per
            violating episode (``None``: write nothing).
        progress: a progress bar over the generations.
        shield: run under the shield (``False``: the policy alone, for comparison).
        method: one of :data:`SEARCH_METHODS`.
        shield_model: the shield's J, ``"offline"`` or ``"online"``.

    Returns:
        The report: episodes, worst clearance, violating episodes and steps, the
        uncertified steps, the worst candidate, each generation's worst, and the cases.
    """
    check.one_of("policy", policy, FALSIFY_POLICIES)
    check.one_of("method", method, SEARCH_METHODS)
    if policy == "model" and (model_path is None or not Path(model_path).exists()):
        raise ValueError(f"policy='model' needs model_path, an SB3 .zip; got {model_path!r}")
    check.integer_at_least("generations", generations, 1)
    check.integer_at_least("population", population, 2)
    check.in_range("elite", elite, 1.0 / population, 1.0)
    check.positive("episode_seconds", episode_seconds)
    if isinstance(kinds, str) or not kinds or any(k not in TRAP_KINDS for k in kinds):
        raise ValueError(f"kinds must be a non-empty tuple of {TRAP_KINDS}, got {kinds!r}")
    rng = np.random.default_rng(seed)
    n_kinds = len(kinds)
    means, spreads = np.full((n_kinds, TASK_PARAMETERS), 0.5), np.full((n_kinds,
                                                                        TASK_PARAMETERS), 0.3)
    weights = np.full(n_kinds, 1.0 / n_kinds)
    n_elite = max(1, int(round(elite * population)))
    cases: list[dict[str, Any]] = []
    history: list[float] = []
    totals = {"episodes": 0, "violating_episodes": 0, "violation_steps": 0,
              "uncertified_steps": 0}
    per_kind = dict.fromkeys(kinds, 0)
    worst: dict[str, Any] = {"min_clearance": np.inf}
    folder = None if out is None else Path(out)
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
    for g in tqdm(range(generations), desc=f"falsify {policy}/{action_mode}",
                  disable=not progress):
        if method == "uniform":  # the kinds in turn: a census with equal shares
            choice = (np.arange(population) + g * population) % n_kinds
        else:
            choice = rng.choice(n_kinds, size=population, p=weights)
        if method == "uniform":
            params = rng.uniform(0.0, 1.0, (population, TASK_PARAMETERS))
        else:
            params = np.clip(means[choice] + spreads[choice] * rng.standard_normal(
                (population, TASK_PARAMETERS)), 0.0, 1.0)
        scenarios = [trap_scenario(kinds[c], x, duration=episode_seconds)
                     for c, x in zip(choice, params, strict=True)]
        seeds = [_episode_seed(seed, g, i) for i in range(population)]
        result = run_episodes(scenarios, seeds, policy, action_mode, model_path, shield,
                              shield_model)
        score = result["min_clearance"]
        totals["episodes"] += population
        for c in choice:
            per_kind[kinds[c]] += 1
        totals["violating_episodes"] += int(np.sum(result["violation_steps"] > 0))
        totals["violation_steps"] += int(result["violation_steps"].sum())
        totals["uncertified_steps"] += int(result["uncertified_steps"].sum())
        history.append(float(score.min()))
        for i in np.argsort(score):
            entry = {"kind": kinds[choice[i]], "params": params[i].tolist(),
                     "seed": seeds[i], "policy": policy, "action_mode": action_mode,
                     "shield": shield, "shield_model": shield_model,
                     "episode_seconds": episode_seconds, "min_clearance": float(score[i]),
                     "violation_steps": int(result["violation_steps"][i]), "generation": g}
            if score[i] < worst["min_clearance"]:
                worst = entry
            if score[i] >= 0.0:
                break
            entry["file"] = f"case-{len(cases):04d}.json"
            cases.append(entry)
            if folder is not None:
                (folder / entry["file"]).write_text(
                    json.dumps(scenarios[i].to_dict(), indent=1))
        if method == "uniform":
            continue
        best = np.argsort(score)[:n_elite]  # refit towards the smallest clearance
        for k in range(n_kinds):
            mine = params[best[choice[best] == k]]
            if len(mine) >= 2:
                means[k] = mine.mean(axis=0)
                spreads[k] = np.maximum(mine.std(axis=0), _SPREAD_MIN)
        counts = np.bincount(choice[best], minlength=n_kinds)
        weights = (1.0 - _KIND_FLOOR) * counts / counts.sum() + _KIND_FLOOR / n_kinds
    report = {"policy": policy, "action_mode": action_mode, "shield": shield,
              "shield_model": shield_model, "seed": seed,
              "method": method, "generations": generations, "population": population,
              "episode_seconds": episode_seconds, **totals, "episodes_per_kind": per_kind,
              "worst_clearance": float(worst["min_clearance"]), "worst": worst,
              "generation_worst": history, "cases": cases}
    if folder is not None:
        (folder / "cases.json").write_text(json.dumps(cases, indent=1))
        (folder / "report.json").write_text(json.dumps(report, indent=1))
    return report


def replay(case: str | Path, model_path: str | None = None) -> dict[str, Any]:
    """Run a saved case again alone; its ``cases.json`` line gives the policy and seed.

    Returns the line with the replay's ``replayed_clearance`` and ``replayed_violation_steps``.
    """
    path = Path(case)
    entries = json.loads((path.parent / "cases.json").read_text())
    entry = next((e for e in entries if e.get("file") == path.name), None)
    if entry is None:
        raise ValueError(f"case {path.name!r} is not listed in {path.parent / 'cases.json'}")
    scenario = load_scenario(path)
    result = run_episodes([scenario], [entry["seed"]], entry["policy"],
                          entry["action_mode"], model_path, entry.get("shield", True),
                          entry.get("shield_model", "offline"))
    return {**entry, "replayed_clearance": float(result["min_clearance"][0]),
            "replayed_violation_steps": int(result["violation_steps"][0])}


def to_markdown(reports: list[dict[str, Any]]) -> str:
    """One row per search: policy, mode, episodes, violations, worst clearance."""
    lines = ["| policy | action mode | search | episodes | violating episodes | "
             "violation steps | uncertified steps | worst clearance (m) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in reports:
        shielded = " (no shield)" if not r.get("shield", True) else \
            " (online J)" if r.get("shield_model") == "online" else ""
        lines.append(f"| {r['policy']}{shielded} | {r['action_mode']} | "
                     f"{r.get('method', 'cem')} | {r['episodes']:,} | "
                     f"{r['violating_episodes']} | {r['violation_steps']:,} | "
                     f"{r['uncertified_steps']:,} | {r['worst_clearance']:+.3f} |")
    return "\n".join(lines)
