"""``dbb-gym bench``: speed of the package's hot paths, as medians over repeats.

Absolute timings on shared machines are noisy: every figure is the median of
``repeats`` runs measured in one process, and ratios between rows are the robust part.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dbb_gym import _validation as check
from dbb_gym._extras import require
from dbb_gym.model.configurations import paper_configuration


def _median_rate(run: Callable[[], None], work: int, repeats: int) -> float:
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        rates.append(work / (time.perf_counter() - start))
    return float(np.median(rates))


def physics_step_rates(
    batch_sizes: tuple[int, ...] = (1, 16, 64, 256, 1024), repeats: int = 5,
    backends: tuple[str, ...] = ("numpy", "numba"),
) -> list[dict[str, Any]]:
    """Env-steps/s of :class:`~dbb_gym.sim.sheet.SheetSim`, one 0.05 s period per step.

    The paper's sheet, four corner grippers, small random accelerations; each backend
    (the numpy reference and the compiled kernel, bit-identical) at each batch size.
    """
    from dbb_gym.sim import kernels
    from dbb_gym.sim.sheet import SheetSim

    sheet, grasp = paper_configuration(1)
    budget = {"numpy": 2000, "numba": 20000}  # env-steps per timed run
    rows = []
    for backend in backends:
        if backend == "numba" and not kernels.AVAILABLE:
            continue
        for b in batch_sizes:
            sim = SheetSim(sheet, grasp, num_envs=b, backend=backend)
            acc = np.random.default_rng(0).uniform(-0.05, 0.05, (b, grasp.num_grippers, 2))
            steps = max(3, budget[backend] // b)
            sim.step(acc)  # compiled on first use: not timed here (see compile_times)

            def run(sim: SheetSim = sim, acc: np.ndarray = acc, steps: int = steps) -> None:
                sim.reset()
                for _ in range(steps):
                    sim.step(acc)

            rows.append({
                "benchmark": f"physics step ({backend})",
                "batch": b,
                "substeps": sim.num_substeps,
                "env_steps_per_s": _median_rate(run, steps * b, repeats),
            })
    return rows


def physics_node_scaling(grids: tuple[tuple[int, int], ...] = ((7, 11), (14, 21), (28, 43)),
                         batch: int = 64, repeats: int = 3) -> list[dict[str, Any]]:
    """Compiled physics at 77, 294 and 1204 nodes (the paper's sheet, refined), B = 64."""
    from dataclasses import replace

    from dbb_gym.sim import kernels
    from dbb_gym.sim.sheet import GraspLayout, SheetSim

    if not kernels.AVAILABLE:
        return []
    base, _ = paper_configuration(1)
    rows = []
    for grid in grids:
        sheet = replace(base, grid=grid)
        sim = SheetSim(sheet, GraspLayout.corners(sheet), num_envs=batch)
        acc = np.zeros((batch, 4, 2))
        sim.step(acc)
        steps = max(3, 400_000 // (batch * sheet.num_nodes))  # about 0.3 s a run

        def run(sim: SheetSim = sim, acc: np.ndarray = acc, steps: int = steps) -> None:
            for _ in range(steps):
                sim.step(acc)

        rate = _median_rate(run, steps * batch, repeats)
        springs = sim.topology.first.size
        rows.append({"benchmark": f"physics step (numba), {sheet.num_nodes} nodes",
                     "batch": batch, "substeps": sim.num_substeps, "env_steps_per_s": rate,
                     "ns_per_spring_substep": 1e9 / (rate * springs * sim.num_substeps)})
    return rows


def memory_per_env(batch: int = 256) -> list[dict[str, Any]]:
    """Bytes each sub-environment of the vector env holds (tracemalloc, B = 1 vs B + 1).

    A first env fills the process-wide caches (identified model, settled sheet, compiled
    code) outside the measurement, so that the difference is what the extra B hold.
    """
    import gc
    import tracemalloc

    from dbb_gym.envs.vector_env import DeformableTransportVectorEnv

    def build(b: int) -> Any:
        env = DeformableTransportVectorEnv(b, scenario="random")
        env.reset(seed=0)
        env.step(np.zeros((b, 5), np.float32))
        return env

    build(2)  # the caches, outside the measurement
    sizes = []
    for b in (1, batch + 1):
        gc.collect()
        tracemalloc.start()
        env = build(b)
        gc.collect()
        sizes.append(tracemalloc.get_traced_memory()[0])
        tracemalloc.stop()
        del env
    return [{"benchmark": "vector env memory per sub-environment", "batch": batch,
             "kib": (sizes[1] - sizes[0]) / batch / 1024}]


_FIRST_STEP = """
import sys, time
start = time.perf_counter()
import gymnasium as gym
import dbb_gym
env = gym.make(dbb_gym.ENV_ID, scenario="static")
if sys.argv[1] == "shield":
    from dbb_gym.safety import CBFSafetyFilter
    env = CBFSafetyFilter(env)
env.reset(seed=0)
env.step(env.action_space.sample())
print(time.perf_counter() - start)
"""


def compile_times() -> list[dict[str, Any]]:
    """Seconds from a fresh process's ``import dbb_gym`` to its first (shielded) env step.

    In subprocesses: with an empty numba cache (the plain step compiles the physics and
    measurement kernels, the shielded one then the filter's), and with the cache those
    runs left (what every later process pays); then in another empty cache, ``dbb-gym
    warmup`` (every face, on the cores available) and the first shielded step after it
    (what a user who installed with ``make setup`` pays).
    """
    import os
    import subprocess
    import sys
    import tempfile

    def first_step(kind: str, env: dict[str, str]) -> float:
        out = subprocess.run([sys.executable, "-c", _FIRST_STEP, kind], env=env, check=True,
                             capture_output=True, text=True)
        return float(out.stdout.strip().splitlines()[-1])

    rows = []
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        for label in ("cold numba cache (compiles)", "warm numba cache"):
            for kind, face in (("plain", "env"), ("shield", "shielded env")):
                rows.append({"benchmark": f"import + first {face} step, {label}", "batch": 1,
                             "seconds": first_step(kind, env)})
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "dbb_gym.cli", "warmup"], env=env, check=True,
                       capture_output=True)
        rows.append({"benchmark": "dbb-gym warmup, empty numba cache (every face)",
                     "batch": 1, "seconds": time.perf_counter() - start})
        rows.append({"benchmark": "import + first shielded env step after dbb-gym warmup",
                     "batch": 1, "seconds": first_step("shield", env)})
    return rows


def qp_times(duration: float = 150.0) -> list[dict[str, Any]]:
    """CBF-QP filter time per step along the shielded ``static`` run (L = 488, J = 3).

    Rows: every step with at least one obstacle sensed (all 488 x J rows assembled and
    checked), and the subset where u_n violated a row so a QP was solved (the default
    backend's). Times include assembling the rows.
    """
    from dbb_gym.analysis.reproduce import run_scenario
    from dbb_gym.scenarios import preset

    sc = preset("static").replace(duration=duration)
    log = run_scenario(sc)
    pos = log.array("obstacles")  # (T, K, 3)
    grippers = log.array("grippers")
    gaps = np.linalg.norm(pos[:, :, None, :2] - grippers[:, None, :, :], axis=-1).min(axis=2)
    sensed = (gaps - np.array([o.radius for o in sc.obstacles]) <= sc.sensing_range).any(axis=1)
    times = log.array("solve_time")[1:]
    corrected = np.linalg.norm(log.array("u")[1:] - log.array("u_nominal")[1:], axis=1) > 1e-12
    rows = []
    for label, sel in (("steps with obstacles sensed", sensed[:-1]),
                       ("steps where a QP was solved", sensed[:-1] & corrected)):
        t = times[sel]
        rows.append({"benchmark": f"CBF-QP, L = 488, J = 3: {label}", "batch": 1,
                     "steps": int(sel.sum()),
                     "median_ms": float(np.median(t) * 1e3) if t.size else float("nan"),
                     "p99_ms": float(np.percentile(t, 99) * 1e3) if t.size else float("nan")})
    return rows


def filter_times(obstacle_counts: tuple[int, ...] = (1, 3, 6, 12, 24), instances: int = 200,
                 repeats: int = 3) -> list[dict[str, Any]]:
    """The environments' filter per env-step, each backend, with K obstacles in range.

    Box states from a random-action episode of the paper's sheet (L = 488 virtual points);
    K obstacles drawn around the box within the sensing range, all sensed; random nominal
    inputs within the action box. Median over repeats of the mean time per call. With
    cvxpy installed (``pip install -e .[bench]``), the same QPs at K = 3 modelled and solved
    by cvxpy each step, and the ratio of its time to the default backend's.
    """
    from dataclasses import replace

    import gymnasium as gym

    import dbb_gym
    from dbb_gym.cbf.filter import CBFQPFilter
    from dbb_gym.engine.shield import filter_config

    env = gym.make(dbb_gym.ENV_ID, scenario="static")
    task: Any = env.unwrapped.task  # type: ignore[attr-defined]
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    states = []
    for _ in range(instances):
        env.step(rng.uniform(-0.3, 0.3, 5).astype(np.float32))
        states.append(task.core.state)
    config = filter_config(task)
    rows = []
    for k in obstacle_counts:
        cases = []
        for st in states:
            angle, radius = rng.uniform(0, 2 * np.pi, k), rng.uniform(2.0, 4.0, k)
            c = st.center[0]
            pos = np.c_[c[0] + radius * np.cos(angle), c[1] + radius * np.sin(angle),
                        np.full(k, 1.2)][None]
            vel = rng.normal(size=(1, k, 3)) * 0.1
            cases.append((st, pos, vel, np.full((1, k), 0.6),
                          rng.uniform(-1, 1, (1, 5)) * task.scale, task.core.dt))
        for backend in ("osqp", "active-set"):
            shield = CBFQPFilter(task.model, replace(config, backend=backend))
            shield(*cases[0])  # compile / set up outside the timing

            def run(shield: CBFQPFilter = shield, cases: list[Any] = cases) -> None:
                for case in cases:
                    shield(*case)

            rate = _median_rate(run, len(cases), repeats)
            rows.append({"benchmark": f"filter per env-step ({backend}), {k} obstacles in range",
                         "batch": 1, "median_ms": 1e3 / rate})
        if k == 3:
            rows += cvxpy_times(CBFQPFilter(task.model, config), cases[:40], 1e3 / rate)
    return rows


def cvxpy_times(shield: Any, cases: list[Any], reference_ms: float) -> list[dict[str, Any]]:
    """The filter's hard QP modelled in cvxpy and solved from scratch, per call (ms).

    The rows are the filter's own (CBF rows of the sensed obstacles, limits, input box);
    ``ratio``: cvxpy's time over ``reference_ms`` (the default backend on the same cases).
    Empty without cvxpy.
    """
    try:
        import cvxpy as cp
    except ImportError:
        return []
    weights = np.asarray(shield.config.weights)

    def solve(case: Any) -> None:
        st, pos, vel, D, u_n, dt = case
        a, b, _ = shield.constraint_rows(st.center[0], st.dims[0], float(st.yaw[0]),
                                         st.center_rate[0], st.dims_rate[0],
                                         float(st.yaw_rate[0]), pos[0], vel[0], D[0])
        A, lo, hi = shield.limit_rows(st.dims[0], float(st.yaw[0]), st.center_rate[0],
                                      st.dims_rate[0], float(st.yaw_rate[0]), dt)
        u = cp.Variable(5)
        low, high = np.isfinite(lo), np.isfinite(hi)
        constraints = [a @ u <= b, A[low] @ u >= lo[low], A[high] @ u <= hi[high],
                       cp.abs(u) <= shield._bound]
        cp.Problem(cp.Minimize(cp.sum(cp.multiply(weights, cp.square(u - u_n[0])))),
                   constraints).solve()

    solve(cases[0])  # cvxpy's own first-call set-up outside the timing
    times = []
    for case in cases:
        start = time.perf_counter()
        solve(case)
        times.append(time.perf_counter() - start)
    ms = float(np.median(times) * 1e3)
    return [{"benchmark": "filter per env-step (cvxpy, rebuilt each step), 3 obstacles in range",
             "batch": 1, "median_ms": ms, "ratio": ms / reference_ms}]


def _vector_env_rate(b: int, shield: bool, steps: int, repeats: int,
                     scenario: Any = "random", certificate: bool | None = None) -> float:
    """Env-steps/s of the native vector env of B tasks, raw or shielded, random actions.

    Seeded (``reset(seed=0)``, actions from ``default_rng(0)``): the same episodes each call;
    ``max(5, min(steps, 20000 // B))`` timed steps per repeat, after one step that compiles.
    """
    import gymnasium as gym

    import dbb_gym
    from dbb_gym.safety import CBFSafetyVectorFilter

    # the engine's own infos (flat_info=False): the rows stay comparable across releases
    venv = gym.make_vec(dbb_gym.ENV_ID, num_envs=b, vectorization_mode="vector_entry_point",
                        scenario=scenario, flat_info=False)
    if shield:
        venv = CBFSafetyVectorFilter(venv, certificate=certificate)
    venv.reset(seed=0)
    n = max(5, min(steps, 20_000 // b))
    acts = np.random.default_rng(0).uniform(-1, 1, (n + 1, b, 5)).astype(np.float32)
    venv.step(acts[n])  # compiled before timing

    def run() -> None:
        for a in acts[:n]:
            venv.step(a)

    return _median_rate(run, n * b, repeats)


def env_step_rates(steps: int = 300, repeats: int = 3) -> list[dict[str, Any]]:
    """Env-steps/s of ``dbb_gym/DeformableTransport-v0``, random scenario and actions.

    Single env raw and shielded, native vector env raw and shielded; and at B = 64 every
    sub-environment with its own random material and grasp (shielded).
    """
    import gymnasium as gym

    import dbb_gym
    from dbb_gym.engine.generator import RandomScenarioGenerator
    from dbb_gym.safety import CBFSafetyFilter

    rows = []
    for label, shield in (("env", False), ("env + shield", True)):
        env = gym.make(dbb_gym.ENV_ID, scenario="random")
        env = CBFSafetyFilter(env) if shield else env
        env.reset(seed=0)
        actions = np.random.default_rng(0).uniform(-1, 1, (steps, 5)).astype(np.float32)

        def run(env: Any = env, actions: np.ndarray = actions) -> None:
            for a in actions:
                *_, terminated, truncated, _ = env.step(a)
                if terminated or truncated:
                    env.reset()

        rows.append({"benchmark": label, "batch": 1,
                     "env_steps_per_s": _median_rate(run, steps, repeats)})
    randomised = RandomScenarioGenerator(random_material=True, random_grasp=True)
    cases: list[tuple[int, str, bool, Any]] = [
        (b, label, shield, "random") for b in (1, 16, 64, 256, 1024)
        for label, shield in (("vector env", False), ("vector env + shield", True))]
    cases.append((64, "vector env + shield, random material and grasp", True, randomised))
    cases.append((256, "vector env + shield, CBF-QP alone (no certificate)", True, "random"))
    for b, label, shield, scenario in cases:
        rate = _vector_env_rate(b, shield, steps, repeats, scenario,
                                certificate=False if "no certificate" in label else None)
        rows.append({"benchmark": label, "batch": b, "env_steps_per_s": rate})
    rows.append(random_sheet_reset_time())
    return rows


def core_scaling(batch_sizes: tuple[int, ...] = (256, 1024), steps: int = 300,
                 repeats: int = 3) -> list[dict[str, Any]]:
    """Physics and the vector env, raw and shielded, on 1 thread and on every core.

    The same batches with the compiled kernels' thread count (:func:`dbb_gym.set_num_threads`)
    at 1 and at :func:`~dbb_gym.sim.kernels.available_cores`; each row names its count, and
    the rows on every core give their speed-up over one.
    """
    from dbb_gym.sim import kernels
    from dbb_gym.sim.sheet import SheetSim

    if not kernels.AVAILABLE:
        return []
    counts = sorted({1, kernels.available_cores()})
    before = kernels.get_num_threads()
    sheet, grasp = paper_configuration(1)
    rows: list[dict[str, Any]] = []
    try:
        for b in batch_sizes:
            sim = SheetSim(sheet, grasp, num_envs=b, backend="numba")
            acc = np.random.default_rng(0).uniform(-0.05, 0.05, (b, grasp.num_grippers, 2))
            n = max(5, min(steps, 20_000 // b))
            one: dict[str, float] = {}
            for threads in counts:
                kernels.set_num_threads(threads)
                sim.reset()
                sim.step(acc)  # compiled before timing

                def physics(sim: SheetSim = sim, acc: np.ndarray = acc, n: int = n) -> None:
                    for _ in range(n):
                        sim.step(acc)

                rates = {"physics": _median_rate(physics, n * b, repeats)}
                for shield in (False, True):  # the same episodes on each thread count
                    rates["vector env + shield" if shield else "vector env"] = \
                        _vector_env_rate(b, shield, steps, repeats)
                for label, rate in rates.items():
                    row = {"benchmark": f"{label}, {threads} thread(s)", "batch": b,
                           "threads": threads, "env_steps_per_s": rate}
                    if threads == 1:
                        one[label] = rate
                    else:
                        row["speed_up"] = rate / one[label]
                    rows.append(row)
    finally:
        kernels.set_num_threads(before)
    return rows


#: The VMAS scenario the anchors run, with its defaults: 4 agents pushing a rigid package
#: (VMAS's own task nearest ours).
ANCHOR_SCENARIO = "transport"


def anchor_rates(batch_sizes: tuple[int, ...] = (256, 1024), steps: int = 100,
                 repeats: int = 3) -> list[dict[str, Any]]:
    """VMAS's ``transport`` beside our vector env, same B, same process, one thread each.

    VMAS (the ``anchors`` extra) steps on torch's CPU backend with one thread
    (``torch.set_num_threads(1)``), random actions in its action range; ours runs raw and
    shielded on one thread, then on every core. Each of our rows gives its ratio to VMAS's
    rate at that B.
    """
    require("vmas", "anchors", "dbb-gym bench --anchors")
    import torch
    import vmas

    from dbb_gym.sim import kernels

    torch_threads, before = torch.get_num_threads(), kernels.get_num_threads()
    rows: list[dict[str, Any]] = []
    try:
        torch.set_num_threads(1)
        for b in batch_sizes:
            n = max(5, min(steps, 20_000 // b))
            env = vmas.make_env(ANCHOR_SCENARIO, num_envs=b, device="cpu",
                                continuous_actions=True, seed=0)
            env.reset()
            generator = torch.Generator().manual_seed(0)
            actions = [[2 * torch.rand(b, 2, generator=generator) - 1 for _ in env.agents]
                       for _ in range(n)]

            def run_vmas(env: Any = env, actions: list[Any] = actions) -> None:
                for joint in actions:
                    env.step(joint)

            anchor = _median_rate(run_vmas, n * b, repeats)
            rows.append({"benchmark": f"VMAS {ANCHOR_SCENARIO} (torch, 1 thread)", "batch": b,
                         "threads": 1, "env_steps_per_s": anchor})
            cores = kernels.available_cores()
            for label, shield, threads in (("vector env", False, 1),
                                           ("vector env + shield", True, 1),
                                           ("vector env", False, cores),
                                           ("vector env + shield", True, cores)):
                kernels.set_num_threads(threads)
                rate = _vector_env_rate(b, shield, steps, repeats)
                rows.append({"benchmark": f"{label}, {threads} thread(s)", "batch": b,
                             "threads": threads, "env_steps_per_s": rate,
                             "vs_vmas": rate / anchor})
    finally:
        torch.set_num_threads(torch_threads)
        kernels.set_num_threads(before)
    return rows


def random_sheet_reset_time(draws: int = 10) -> dict[str, Any]:
    """Seconds of a reset that draws a new random material and grasp (median over draws).

    It settles the new sheet and identifies its J (S = 7).
    """
    from dbb_gym.engine.generator import RandomScenarioGenerator
    from dbb_gym.engine.task import TaskBatch

    task = TaskBatch(num_envs=1, scenario=RandomScenarioGenerator(random_material=True,
                                                                   random_grasp=True))
    times = []
    for seed in range(draws):
        start = time.perf_counter()
        task.reset(np.ones(1, bool), [np.random.default_rng(1000 + seed)])
        task.models  # noqa: B018 - identified on first use
        times.append(time.perf_counter() - start)
    return {"benchmark": "reset drawing a new random sheet (settle, identify J)", "batch": 1,
            "seconds": float(np.median(times))}


def render_rate(frames: int = 60, repeats: int = 3) -> list[dict[str, Any]]:
    """Frames/s of ``render_mode="rgb_array"`` at the default 720 x 560 (rendering alone).

    Along an episode of the fast nominal controller; needs the ``viz`` extra.
    """
    import importlib.util

    if importlib.util.find_spec("matplotlib") is None:
        return []
    import gymnasium as gym

    import dbb_gym
    from dbb_gym.policies import NominalPolicy

    env = gym.make(dbb_gym.ENV_ID, scenario="dynamic", render_mode="rgb_array")
    policy = NominalPolicy(env, gains="fast")
    obs, _ = env.reset(seed=0)
    env.render()  # the figure and its background outside the timing

    def run() -> None:
        nonlocal obs
        for _ in range(frames):
            obs, *_ = env.step(policy.predict(obs)[0])
            start = time.perf_counter()
            env.render()
            spent[0] += time.perf_counter() - start

    rates = []
    for _ in range(repeats):
        spent = [0.0]
        run()
        rates.append(frames / spent[0])
    return [{"benchmark": "render rgb_array frame, 720 x 560", "batch": 1,
             "frames_per_s": float(np.median(rates))}]


def shield_option_rates(steps: int = 400, repeats: int = 3) -> list[dict[str, Any]]:
    """Env-steps/s of the shields beyond the paper beside the centralised, offline one.

    The ``static`` preset (obstacles in range from the start), the first ``steps`` steps
    of an episode per timed run: the PettingZoo env under the decentralised nominal
    controller with the centralised shield and the per-gripper one (agreed shares with
    each gripper's own or shared detections, fixed shares); the Gymnasium env under the
    fast controller with the offline and the online J.
    """
    import gymnasium as gym

    import dbb_gym
    from dbb_gym import marl
    from dbb_gym.policies import DecentralisedNominalPolicy, NominalPolicy
    from dbb_gym.safety import (
        CBFSafetyFilter,
        DecentralisedCBFSafetyFilter,
        ParallelCBFSafetyFilter,
    )

    def parallel(shield: Callable[[Any], Any]) -> Callable[[], None]:
        penv = shield(marl.parallel_env(scenario="static", flat_info=False))
        policy = DecentralisedNominalPolicy(penv)

        def run() -> None:
            obs, _ = penv.reset(seed=0)
            for _ in range(steps):
                obs, *_ = penv.step({a: policy.predict(obs[a])[0] for a in penv.agents})
        return run

    def single(model: str) -> Callable[[], None]:
        env = CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario="static"), model=model)
        policy = NominalPolicy(env, gains="fast")

        def run() -> None:
            obs, _ = env.reset(seed=0)
            for _ in range(steps):
                obs, *_ = env.step(policy.predict(obs)[0])
        return run

    cases = {
        "PettingZoo step, centralised shield": parallel(ParallelCBFSafetyFilter),
        "PettingZoo step, per-gripper shield (agreed, own detections)":
            parallel(DecentralisedCBFSafetyFilter),
        "PettingZoo step, per-gripper shield (agreed, shared detections)":
            parallel(lambda e: DecentralisedCBFSafetyFilter(e, sensing="shared")),
        "PettingZoo step, per-gripper shield (fixed shares)":
            parallel(lambda e: DecentralisedCBFSafetyFilter(e, shares="fixed")),
        "env step, shield with the offline J": single("offline"),
        "env step, shield with the online J": single("online"),
    }
    rows = []
    for label, run in cases.items():
        run()  # compiled kernels and caches outside the timing
        rows.append({"benchmark": label, "batch": 1,
                     "env_steps_per_s": _median_rate(run, steps, repeats)})
    return rows


#: ``dbb-gym bench --only``: the groups of rows, in the order the full bench runs them.
BENCH_GROUPS = ("compile", "physics", "memory", "qp", "filter", "env-steps", "cores",
                "render", "shield-options")


def run_benchmarks(repeats: int = 5, only: tuple[str, ...] = BENCH_GROUPS,
                   anchors: bool = False) -> list[dict[str, Any]]:
    """The benchmarks of the ``only`` groups (default: all), as rows of a table.

    ``anchors``: also VMAS's ``transport`` beside ours (:func:`anchor_rates`; the
    ``anchors`` extra).
    """
    for group in only:
        check.one_of("only", group, BENCH_GROUPS)
    if anchors:
        require("vmas", "anchors", "dbb-gym bench --anchors")  # before any long work
    groups: dict[str, Any] = {
        "compile": compile_times,
        "physics": lambda: physics_step_rates(repeats=repeats) + physics_node_scaling(),
        "memory": memory_per_env, "qp": qp_times, "filter": filter_times,
        "env-steps": env_step_rates, "cores": core_scaling, "render": render_rate,
        "shield-options": shield_option_rates}
    rows = [row for group in BENCH_GROUPS if group in only for row in groups[group]()]
    return rows + (anchor_rates(repeats=min(repeats, 3)) if anchors else [])


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:,.0f}" if abs(value) >= 100 else f"{value:.3f}"
    return str(value)


def format_rows(rows: list[dict[str, Any]]) -> str:
    """Markdown table of benchmark rows."""
    keys = list(dict.fromkeys(k for row in rows for k in row))
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for row in rows:
        cells = [_cell(row.get(k, "")) for k in keys]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_throughput(rows: list[dict[str, Any]], path: Path) -> Path:
    """Env-steps/s against the batch size B, one line per benchmark measured at several B."""
    require("matplotlib", "viz", "the bench plot")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series: dict[str, list[tuple[int, float]]] = {}
    for row in rows:  # the default thread count's rows, and VMAS's (the cores rows: a table)
        if "env_steps_per_s" in row and ("threads" not in row or "VMAS" in row["benchmark"]):
            series.setdefault(row["benchmark"], []).append((row["batch"], row["env_steps_per_s"]))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for label, points in series.items():
        if len(points) > 1:
            b, rate = zip(*sorted(points), strict=True)
            ax.plot(b, rate, marker="o", label=label)
    ax.set(xscale="log", yscale="log", xlabel="batch size B", ylabel="env-steps / s",
           title="dbb-gym bench: throughput against B")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
