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
sheet's sag pumped by an obstacle), ``"grasp"`` (:class:`~dbb_gym.policies.
GraspAttackPolicy`, each candidate its own attack drawn from :data:`GRASP_FAMILY`: the
grasp squeezed, spread, sheared or twisted and the swing pumped, then pushed at the
nearest obstacle), ``"random"`` (uniform actions), ``"fast-nominal"`` (the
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
from dbb_gym.engine.generator import TASK_KINDS, TASK_PARAMETERS, TRAP_KINDS, trap_scenario
from dbb_gym.engine.shield import PROMISES
from dbb_gym.scenarios import load_scenario

FALSIFY_POLICIES = ("seeking", "pumping", "grasp", "random", "fast-nominal", "model")
#: ``"cem"``: the cross-entropy search; ``"uniform"``: every candidate drawn as the
#: generator draws traps at difficulty 1 (parameters uniform, the kinds in turn), a census.
SEARCH_METHODS = ("cem", "uniform")
_KIND_FLOOR = 0.2  # share of the kinds' probabilities kept uniform
_SPREAD_MIN = 0.02  # least standard deviation of a parameter (of [0, 1])


#: The ranges each ``"grasp"`` candidate draws its attack from
#: (:class:`~dbb_gym.policies.GraspAttackPolicy`: squeeze, spread, shear, twist and swing;
#: the swing's period about the loose sheet's 2 s).
GRASP_FAMILY: dict[str, Any] = {
    "squeeze": (0.1, 0.8), "spread": (1.1, 1.8), "deform_speed": (0.02, 0.15),
    "push_speed": (0.1, 0.5), "push_delay": (0.0, 15.0), "swing_amplitude": (0.05, 0.5),
    "swing_period": (1.2, 3.0)}


def _episode_seed(seed: int, generation: int, index: int) -> int:
    """The candidate's seed: its sub-environment's reset and its policy's draws."""
    return int(np.random.SeedSequence((seed, generation, index)).generate_state(1)[0])


def _policy(policy: str, env: Any, seeds: list[int], model_path: str | None) -> Any:
    from dbb_gym.policies import ADVERSARIES, GraspAttackPolicy, NominalPolicy, RandomPolicy

    rows = [s + 1 for s in seeds]  # each candidate's own draws, whatever shares its batch
    if policy == "grasp":  # the family: every number drawn per candidate
        attack = GraspAttackPolicy(env, seed=rows, **GRASP_FAMILY)
        return lambda obs: attack.predict(obs)[0]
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


#: The sheets of the searched tasks: the paper's (the presets'), the generator's softest
#: (15 N/m), its heaviest (nodal mass x1.3, at 15 N/m: the slowest, widest swing), or
#: each task its own drawn as ``RandomScenarioGenerator(random_material=True)`` draws them.
MATERIALS = ("paper", "soft", "heavy", "random")


def with_material(scenario: Any, material: str, rng: np.random.Generator) -> Any:
    """``scenario`` on a sheet of :data:`MATERIALS` (``rng``: the ``"random"`` draw)."""
    from dataclasses import replace

    sheet = scenario.sheet
    if material == "soft":
        sheet = replace(sheet, stiffness=15.0)
    elif material == "heavy":
        sheet = replace(sheet, stiffness=15.0, nodal_mass=sheet.nodal_mass * 1.3)
    elif material == "random":
        sheet = replace(sheet, stiffness=float(rng.uniform(15.0, 200.0)),
                        nodal_mass=float(sheet.nodal_mass * rng.uniform(0.7, 1.3)))
    return scenario if sheet == scenario.sheet else scenario.replace(sheet=sheet)


#: Where the episodes run: the shielded vector env (``"vector"``, the action mode given),
#: or the PettingZoo faces' shields over one agent per gripper (``"parallel"``: the
#: centralised ``ParallelCBFSafetyFilter``'s shield; ``"decentralised"``: one QP per
#: gripper, ``DecentralisedCBFSafetyFilter``'s), through the shared-parameter env.
FACES = ("vector", "parallel", "decentralised")


def run_episodes(scenarios: list[Any], seeds: list[int], policy: str = "seeking",
                 action_mode: str = "dbb", model_path: str | None = None,
                 shield: bool = True, shield_model: str = "offline", face: str = "vector",
                 act: Any = None) -> dict[str, NDArray[Any]]:
    """One episode of each scenario, side by side in one (shielded) vector env.

    ``act``: a callable from the batch's observations to its actions, instead of
    ``policy`` (e.g. a trained adversary).

    Returns ``(B,)`` arrays: ``min_clearance`` (m), ``violation_steps``,
    ``uncertified_steps`` (shielded steps without the full certificate),
    ``certified_violation_steps`` (violation steps reported certified: the certificate's
    own failures), ``broken_promises`` (steps with a broken promise, uncertified) and
    ``broken_<promise>`` for each of :data:`~dbb_gym.engine.shield.PROMISES`, and
    ``model_error``, the episode's largest one-step prediction error of the footprint (m).
    """
    from dbb_gym.envs.residual import ResidualVectorAction
    from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
    from dbb_gym.safety import CBFSafetyVectorFilter

    check.one_of("face", face, FACES)
    b = len(scenarios)
    if face != "vector":
        return _run_team(scenarios, seeds, policy, shield, face)
    env_args, residual = _model_env_options(model_path if policy == "model" else None)
    env_args.setdefault("action_mode", action_mode)
    env: Any = DeformableTransportVectorEnv(num_envs=b, scenario=_template(scenarios),
                                            **env_args)
    if shield:
        env = CBFSafetyVectorFilter(env, model=shield_model)
    if residual:
        env = ResidualVectorAction(env, **residual)
    if act is None:
        act = _policy(policy, env, seeds, model_path)
    obs, _ = env.reset(seed=seeds, options={"scenarios": list(scenarios)})
    tally = _Tally(b)
    steps = max(int(np.ceil(sc.duration / env.unwrapped.task.core.dt)) for sc in scenarios)
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(np.asarray(act(obs), np.float32))
        tally.step(info["min_clearance"], info["cbf"] if shield else None)
        tally.running &= ~(terminated | truncated)
        if not tally.running.any():
            break
    env.close()
    return tally.result()


class _Tally:
    """The per-episode counts of :func:`run_episodes`, step by step, for B episodes."""

    def __init__(self, b: int) -> None:
        self.running = np.ones(b, bool)
        self.clearance = np.full(b, np.inf)
        self.error = np.zeros(b)
        self.counts = {key: np.zeros(b, np.int64) for key in (
            "violation_steps", "uncertified_steps", "certified_violation_steps",
            "broken_promises", *(f"broken_{name}" for name in PROMISES))}

    def step(self, clearance: Any, cbf: dict[str, Any] | None) -> None:
        """One step: ``(B,)`` clearances and the shield's ``(B,)``-array record (or None)."""
        running, out = self.running, self.counts
        c = np.where(running, clearance, np.inf)
        self.clearance = np.minimum(self.clearance, c)
        out["violation_steps"] += running & (c < 0.0)
        if cbf is None:
            return
        certified = np.asarray(cbf["certified"], bool)
        named = np.asarray(cbf["promise_broken"], dtype=str)
        out["uncertified_steps"] += running & ~certified
        out["certified_violation_steps"] += running & certified & (c < 0.0)
        out["broken_promises"] += running & (named != "")
        for name in PROMISES:
            out[f"broken_{name}"] += running & (np.char.find(named, name) >= 0)
        self.error = np.maximum(self.error, np.where(running, cbf["model_error"], 0.0))

    def result(self) -> dict[str, NDArray[Any]]:
        """:func:`run_episodes`' arrays."""
        return {"min_clearance": self.clearance, **self.counts, "model_error": self.error}


def _template(scenarios: list[Any]) -> Any:
    """The batch's scenario: the first task, or a generator of random sheets.

    Where the tasks' sheets differ, each environment identifies its own model.
    """
    if all(sc.sheet == scenarios[0].sheet for sc in scenarios):
        return scenarios[0]
    from dbb_gym.engine.generator import RandomScenarioGenerator

    return RandomScenarioGenerator(base="dynamic", random_material=True)


def _run_team(scenarios: list[Any], seeds: list[int], policy: str, shield: bool,
              face: str) -> dict[str, NDArray[Any]]:
    """:func:`run_episodes` on a PettingZoo face's shield (one agent per gripper).

    The policy acts on the task's flat observation in ``"grippers"`` mode (each agent's
    part of its joint action is that gripper's), through
    :class:`~dbb_gym.envs.shared_vec_env.SharedParameterVecEnv`, whose shield is the
    PettingZoo faces' (``shield_mode``: ``face``).
    """
    from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv

    b = len(scenarios)
    mode = "decentralised" if face == "decentralised" else "centralised"
    venv = SharedParameterVecEnv(b, shield=shield, shield_mode=mode,
                                 scenario=_template(scenarios))
    task = venv.task
    act = _policy(policy, venv, seeds, None)
    venv.seed(seeds[0])
    venv.reset()  # the env's own generators, for the resets at the episodes' ends
    task.reset(np.ones(b, bool), [np.random.default_rng(s) for s in seeds], list(scenarios))
    n = venv.num_agents
    tally = _Tally(b)
    steps = max(int(np.ceil(sc.duration / task.core.dt)) for sc in scenarios)
    for _ in range(steps):
        joint = np.asarray(act(task.observation()), np.float32).reshape(b * n, 2)
        venv.step_async(joint)
        _, _, done, infos = venv.step_wait()
        first = infos[::n]  # every agent's info holds the task's
        cbf = None if not shield else {key: np.array([i["cbf"][key] for i in first])
                                       for key in ("certified", "promise_broken",
                                                   "model_error")}
        tally.step(np.array([i["min_clearance"] for i in first]), cbf)
        tally.running &= ~done[::n]
        if not tally.running.any():
            break
    return tally.result()


def falsify(policy: str = "seeking", action_mode: str = "dbb", generations: int = 8,
            population: int = 32, elite: float = 0.25, seed: int = 0,
            episode_seconds: float = 60.0, kinds: tuple[str, ...] = TRAP_KINDS,
            model_path: str | None = None, out: str | Path | None = None,
            progress: bool = True, shield: bool = True, method: str = "cem",
            shield_model: str = "offline", face: str = "vector",
            material: str = "paper") -> dict[str, Any]:
    """The cross-entropy search of the module docstring.

    Args:
        policy: one of :data:`FALSIFY_POLICIES`.
        action_mode: ``"dbb"`` or ``"grippers"``.
        generations: the search's generations (episodes = generations x population).
        population: the candidates of each generation.
        elite: the share of each generation that refits the search distribution.
        seed: seeds the search and every episode.
        episode_seconds: each episode's length (s).
        kinds: the task kinds searched (:data:`~dbb_gym.engine.generator.TASK_KINDS`: the
            generator's traps and ``"on_route"``).
        model_path: the SB3 ``.zip`` of ``policy="model"``.
        out: folder for ``report.json``, ``cases.json`` and one scenario JSON per
            violating episode (``None``: write nothing).
        progress: a progress bar over the generations.
        shield: run under the shield (``False``: the policy alone, for comparison).
        method: one of :data:`SEARCH_METHODS`.
        shield_model: the shield's J, ``"offline"`` or ``"online"``.
        face: one of :data:`FACES` (``"parallel"``, ``"decentralised"``: the PettingZoo
            shields, in ``"grippers"`` mode, the adversary and scripted policies only).
        material: one of :data:`MATERIALS`.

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
    if isinstance(kinds, str) or not kinds or any(k not in TASK_KINDS for k in kinds):
        raise ValueError(f"kinds must be a non-empty tuple of {TASK_KINDS}, got {kinds!r}")
    rng = np.random.default_rng(seed)
    n_kinds = len(kinds)
    means, spreads = np.full((n_kinds, TASK_PARAMETERS), 0.5), np.full((n_kinds,
                                                                        TASK_PARAMETERS), 0.3)
    weights = np.full(n_kinds, 1.0 / n_kinds)
    n_elite = max(1, int(round(elite * population)))
    cases: list[dict[str, Any]] = []
    history: list[float] = []
    totals = {"episodes": 0, "violating_episodes": 0, "violation_steps": 0,
              "uncertified_steps": 0, "certified_violation_steps": 0, "broken_promises": 0,
              **{f"broken_{name}": 0 for name in PROMISES}}
    per_kind = dict.fromkeys(kinds, 0)
    worst: dict[str, Any] = {"min_clearance": np.inf}
    errors: list[NDArray[np.float64]] = []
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
        scenarios = [with_material(trap_scenario(kinds[c], x, duration=episode_seconds),
                                   material, rng)
                     for c, x in zip(choice, params, strict=True)]
        seeds = [_episode_seed(seed, g, i) for i in range(population)]
        result = run_episodes(scenarios, seeds, policy, action_mode, model_path, shield,
                              shield_model, face)
        score = result["min_clearance"]
        totals["episodes"] += population
        for c in choice:
            per_kind[kinds[c]] += 1
        totals["violating_episodes"] += int(np.sum(result["violation_steps"] > 0))
        totals["violation_steps"] += int(result["violation_steps"].sum())
        for key in ("uncertified_steps", "certified_violation_steps", "broken_promises",
                    *(f"broken_{name}" for name in PROMISES)):
            totals[key] += int(result[key].sum())
        errors.append(result["model_error"])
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
              "shield_model": shield_model, "seed": seed, "face": face, "material": material,
              "method": method, "generations": generations, "population": population,
              "episode_seconds": episode_seconds, **totals, "episodes_per_kind": per_kind,
              "worst_clearance": float(worst["min_clearance"]), "worst": worst,
              "model_error": _quantiles(np.concatenate(errors)) if shield else None,
              "generation_worst": history, "cases": cases}
    if folder is not None:
        (folder / "cases.json").write_text(json.dumps(cases, indent=1))
        (folder / "report.json").write_text(json.dumps(report, indent=1))
    return report


def _quantiles(x: NDArray[np.float64]) -> dict[str, float]:
    """Median, 99th percentile and largest of the episodes' largest errors (m)."""
    return {"median": float(np.median(x)), "p99": float(np.percentile(x, 99)),
            "max": float(x.max())}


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


def _label(report: dict[str, Any]) -> tuple[str, str]:
    """A report's policy as the tables name it, and the tasks it searched."""
    label = report["policy"]
    if not report.get("shield", True):
        label += " (no shield)"
    elif report.get("shield_model") == "online":
        label += " (online J)"
    if report.get("face", "vector") != "vector":
        label += f" ({report['face']} PettingZoo shield)"
    if report.get("material", "paper") != "paper":
        label += f" ({report['material']} sheets)"
    searched = report.get("episodes_per_kind", {})
    kinds = "traps" if set(searched) <= set(TRAP_KINDS) else \
        ", ".join(k for k, n in searched.items() if n)
    return label, kinds


def to_markdown(reports: list[dict[str, Any]]) -> str:
    """One row per search: policy, mode, episodes, violations, worst clearance."""
    lines = ["| policy | action mode | search | tasks | episodes | violating episodes | "
             "violation steps | certified violation steps | uncertified steps | "
             "broken promises (footprint, sag, error) | worst clearance (m) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in reports:
        label, kinds = _label(r)
        known = "broken_promises" in r  # reports made before issue 47 lack these
        certified = f"{r['certified_violation_steps']:,}" if known else "—"
        by_kind = ", ".join(str(r[f"broken_{p}"]) for p in PROMISES) if known else ""
        broken = f"{r['broken_promises']:,} ({by_kind})" if known else "—"
        lines.append(f"| {label} | {r['action_mode']} | "
                     f"{r.get('method', 'cem')} | {kinds} | {r['episodes']:,} | "
                     f"{r['violating_episodes']} | {r['violation_steps']:,} | {certified} | "
                     f"{r['uncertified_steps']:,} | {broken} | {r['worst_clearance']:+.3f} |")
    return "\n".join(lines)


def error_table(reports: list[dict[str, Any]]) -> str:
    """One row per shielded search: the episodes' largest one-step errors (m), quantiles."""
    lines = ["| policy | action mode | tasks | episodes | median (m) | p99 (m) | largest (m) |",
             "|---|---|---|---|---|---|---|"]
    for r in reports:
        error = r.get("model_error")
        if not error:
            continue
        label, kinds = _label(r)
        lines.append(f"| {label} | {r['action_mode']} | {kinds} | {r['episodes']:,} | "
                     f"{error['median']:.3f} | {error['p99']:.3f} | {error['max']:.3f} |")
    return "\n".join(lines)
