"""The engine: one config, one layout, one snapshot, one shield that certifies what is applied."""

import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import ClipAction, RescaleAction, TransformAction
from gymnasium.wrappers import vector as vector_wrappers
from pettingzoo.utils import BaseParallelWrapper

import dbb_gym
from dbb_gym import ENV_ID
from dbb_gym.control.nominal import NominalController
from dbb_gym.engine import ObservationLayout, Shield, StepSnapshot, TaskBatch, TaskConfig
from dbb_gym.engine.config import RewardWeights
from dbb_gym.engine.generator import RandomScenarioGenerator
from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv
from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
from dbb_gym.model.dbb import gripper_accelerations, gripper_map, rotation_2d
from dbb_gym.policies import DecentralisedNominalPolicy, NominalPolicy
from dbb_gym.safety import (
    CBFQPFilter,
    CBFSafetyFilter,
    CBFSafetyVectorFilter,
    ParallelCBFSafetyFilter,
)
from tests.call_counts import table

STEPS = 12


def test_public_names_are_their_homes_and_the_shims_are_gone():
    import importlib

    import dbb_gym.cbf.filter as filter_module
    import dbb_gym.envs.parallel_env as parallel_env
    import dbb_gym.envs.shields as shields
    from dbb_gym import safety

    assert (safety.CBFSafetyFilter, safety.CBFSafetyVectorFilter) == \
        (shields.CBFSafetyFilter, CBFSafetyVectorFilter)
    assert parallel_env.ParallelCBFSafetyFilter is ParallelCBFSafetyFilter
    assert filter_module.CBFQPFilter is CBFQPFilter
    assert set(safety.__all__) >= {"CBFSafetyFilter", "CBFSafetyVectorFilter",
                                   "ParallelCBFSafetyFilter", "DecentralisedCBFSafetyFilter",
                                   "CBFQPFilter"}
    for old in ("dbb_gym.transport", "dbb_gym.envs.task", "dbb_gym.envs.generator",
                "dbb_gym.safety.wrappers", "dbb_gym.safety.stress", "dbb_gym.safety.filter"):
        with pytest.raises(ModuleNotFoundError):  # moved in 0.x (CHANGELOG)
            importlib.import_module(old)


# ---------------------------------------------------------------- wrapper order
def negate(a):
    return -a


SINGLE_WRAPPERS = {
    "rescale": lambda env: RescaleAction(env, 0.0, 1.0),
    "transform": lambda env: TransformAction(env, negate, env.action_space),
    "clip": lambda env: ClipAction(env),
}


def rollout(env, actions, seed=4):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, reward, _, _, info = env.step(a)
        out += [obs, np.atleast_1d(reward), np.atleast_1d(info["cbf"]["correction"])]
    return out


@pytest.mark.parametrize("mode", ["dbb", "grippers"])
@pytest.mark.parametrize("name", sorted(SINGLE_WRAPPERS))
def test_the_shield_certifies_the_action_that_reaches_the_task(name, mode):
    """Either order of shield and action wrapper equals the shield fed what the wrapper
    passes on: the certificate is always computed for the applied action."""
    wrap = SINGLE_WRAPPERS[name]
    make = lambda: gym.make(ENV_ID, scenario="random", action_mode=mode)  # noqa: E731
    rng = np.random.default_rng(0)
    dim = make().action_space.shape
    low = 0.0 if name == "rescale" else -1.5
    actions = [rng.uniform(low, 1.0, dim).astype(np.float32) for _ in range(STEPS)]
    inner = wrap(make())
    passed_on = [inner.action(a) for a in actions]  # what the wrapper hands to the task
    reference = rollout(CBFSafetyFilter(make(), timing=False), passed_on)
    below = rollout(CBFSafetyFilter(wrap(make()), timing=False), actions)
    above = rollout(wrap(CBFSafetyFilter(make(), timing=False)), actions)
    for ref, b, a in zip(reference, below, above, strict=True):
        np.testing.assert_array_equal(b, ref)
        np.testing.assert_array_equal(a, ref)
    assert np.mean(reference[3::3]) > 0.0  # the shield did intervene


VECTOR_WRAPPERS = {
    "rescale": lambda env: vector_wrappers.RescaleAction(env, 0.0, 1.0),
    "transform": lambda env: vector_wrappers.TransformAction(env, negate),
    "clip": lambda env: vector_wrappers.ClipAction(env),
}


@pytest.mark.parametrize("name", sorted(VECTOR_WRAPPERS))
def test_the_vector_shield_certifies_the_action_that_reaches_the_task(name):
    wrap = VECTOR_WRAPPERS[name]
    make = lambda: DeformableTransportVectorEnv(2, scenario="random")  # noqa: E731
    rng = np.random.default_rng(1)
    low = 0.0 if name == "rescale" else -1.5
    actions = [rng.uniform(low, 1.0, (2, 5)).astype(np.float32) for _ in range(STEPS)]
    passed_on = [wrap(make()).actions(a) for a in actions]
    reference = rollout(CBFSafetyVectorFilter(make(), timing=False), passed_on)
    below = rollout(CBFSafetyVectorFilter(wrap(make()), timing=False), actions)
    above = rollout(wrap(CBFSafetyVectorFilter(make(), timing=False)), actions)
    for ref, b, a in zip(reference, below, above, strict=True):
        np.testing.assert_array_equal(b, ref)
        np.testing.assert_array_equal(a, ref)


class NegateAgents(BaseParallelWrapper):
    """A PettingZoo action wrapper: every agent's action is negated."""

    def step(self, actions):
        return self.env.step({a: -np.asarray(v) for a, v in actions.items()})


def parallel_rollout(env, actions):
    env.reset(seed=2)
    out = []
    for joint in actions:
        obs, rewards, _, _, infos = env.step({a: joint[i] for i, a in enumerate(env.agents)})
        out += [np.stack(list(obs.values())), infos["gripper_0"]["cbf"]["correction"]]
    return out


def test_the_parallel_shield_certifies_the_action_that_reaches_the_task():
    make = lambda: dbb_gym.parallel_env(flat_info=False, scenario="random")  # noqa: E731
    rng = np.random.default_rng(2)
    actions = [rng.uniform(-1, 1, (4, 2)).astype(np.float32) for _ in range(STEPS)]
    reference = parallel_rollout(ParallelCBFSafetyFilter(make(), timing=False),
                                 [-a for a in actions])
    below = parallel_rollout(ParallelCBFSafetyFilter(NegateAgents(make()), timing=False),
                             actions)
    above = parallel_rollout(NegateAgents(ParallelCBFSafetyFilter(make(), timing=False)),
                             actions)
    for ref, b, a in zip(reference, below, above, strict=True):
        np.testing.assert_array_equal(b, ref)
        np.testing.assert_array_equal(a, ref)


def test_a_task_takes_one_shield():
    with pytest.raises(ValueError, match="already shielded"):
        CBFSafetyFilter(ClipAction(CBFSafetyFilter(gym.make(ENV_ID))))
    with pytest.raises(ValueError, match="already shielded"):
        CBFSafetyVectorFilter(CBFSafetyVectorFilter(DeformableTransportVectorEnv(2)))
    env = gym.make(ENV_ID)
    CBFSafetyFilter(env)
    with pytest.raises(ValueError, match="already shielded"):  # beside it, not around it
        CBFSafetyFilter(env)
    with pytest.raises(ValueError, match="DeformableTransportEnv"):
        CBFSafetyFilter(gym.make("CartPole-v1"))


def test_every_layer_of_a_shielded_stack_is_filtered():
    """The shield is the task's: stepping below the wrapper is filtered the same."""
    action = np.full(5, 1.0, np.float32)
    outputs = []
    for through_wrapper in (True, False):
        shielded = CBFSafetyFilter(gym.make(ENV_ID, scenario="static"), timing=False)
        shielded.reset(seed=0)
        step = shielded.step if through_wrapper else shielded.env.step
        for _ in range(3):
            obs, *_, info = step(action)
        outputs.append((obs, info["applied_action"]))
        assert shielded.shield.last_results is not None
    np.testing.assert_array_equal(outputs[0][0], outputs[1][0])
    np.testing.assert_array_equal(outputs[0][1], outputs[1][1])
    assert not np.allclose(outputs[0][1], 1.0)  # the shield changed the action


def test_the_task_resets_its_shield_with_its_episodes():
    venv = CBFSafetyVectorFilter(DeformableTransportVectorEnv(3, scenario="random"))
    venv.reset(seed=0)
    seen = []
    venv.unwrapped.task.shield.reset = lambda env_indices=None: seen.append(  # type: ignore
        np.asarray(env_indices).tolist())
    venv.reset(seed=1, options={"reset_mask": np.array([True, False, True])})
    assert seen == [[0, 2]]


@pytest.mark.slow
@pytest.mark.parametrize("shield_outside", [True, False])
def test_an_adversary_through_an_action_wrapper_never_collides(shield_outside):
    """The obstacle-seeking adversary acting through RescaleAction(0, 1), the shield above
    or below it: no collision (the shield used to certify the [0, 1] action as if applied)."""
    from dbb_gym.policies import ObstacleSeekingPolicy

    make = lambda: DeformableTransportVectorEnv(8, scenario=RandomScenarioGenerator(  # noqa: E731
        difficulty=0.5))
    rescale = lambda env: vector_wrappers.RescaleAction(env, 0.0, 1.0)  # noqa: E731
    if shield_outside:
        venv = CBFSafetyVectorFilter(rescale(make()), timing=False)
    else:
        venv = rescale(CBFSafetyVectorFilter(make(), timing=False))
    policy = ObstacleSeekingPolicy(venv, seed=12)
    obs, _ = venv.reset(seed=12)
    collisions = 0
    for _ in range(600):
        action = (policy.predict(obs)[0] + 1.0) / 2.0  # its intent, in the wrapper's units
        obs, _, _, _, info = venv.step(action.astype(np.float32))
        collisions += int(np.sum(info["cost"] > 0))
    assert collisions == 0


# ---------------------------------------------------------------- config
@pytest.mark.parametrize(("field", "value"), [
    ("action_mode", "joints"), ("control_dt", 0.0), ("control_dt", float("nan")),
    ("num_obstacles", -1), ("num_obstacles", 2.5), ("max_obstacles", True),
    ("action_scale", 0.0), ("action_scale", float("inf")), ("action_scale", "1"),
    ("success_tolerance", (0.1, 0.1)), ("success_tolerance", (0.1, -0.1, 0.1)),
    ("success_tolerance", (0.1, float("nan"), 0.1)), ("hold_time", -1.0),
    ("terminate_on_collision", "no"), ("formation_gain", -1.0),
    ("max_episode_steps", 0), ("max_episode_steps", -1),
    ("reward_weights", {"progres": 1.0}), ("reward_weights", {"progress": float("nan")}),
    ("reward_weights", [1.0]),
])
def test_task_config_names_the_bad_field(field, value):
    with pytest.raises(ValueError, match=field):
        TaskConfig(**{field: value})


def test_unknown_task_arguments_are_named_on_every_face():
    for make in (lambda: gym.make(ENV_ID, sceanrio="static"),
                 lambda: DeformableTransportVectorEnv(2, sceanrio="static"),
                 lambda: dbb_gym.parallel_env(flat_info=False, sceanrio="static"),
                 lambda: SharedParameterVecEnv(2, sceanrio="static")):
        with pytest.raises(TypeError, match="sceanrio"):
            make()


def test_reward_weights_dict_works_on_every_face():
    """Half the progress weight halves the progress reward, on every face."""
    weights = {"progress": 5.0}

    def single(w):
        env = gym.make(ENV_ID, scenario="static", reward_weights=w)
        env.reset(seed=0)
        return env.step(np.full(5, 0.3, np.float32))[4]["reward_progress"]

    def vector(w):
        env = DeformableTransportVectorEnv(2, scenario="static", reward_weights=w)
        env.reset(seed=0)
        return env.step(np.full((2, 5), 0.3, np.float32))[4]["reward_progress"][0]

    def parallel(w):
        env = dbb_gym.parallel_env(flat_info=False, scenario="static", reward_weights=w)
        env.reset(seed=0)
        infos = env.step({a: np.full(2, 0.3, np.float32) for a in env.agents})[4]
        return infos["gripper_0"]["reward_progress"]

    def shared(w):
        env = SharedParameterVecEnv(1, seed=0, scenario="static", reward_weights=w)
        env.reset()
        env.step_async(np.full((env.num_envs, 2), 0.3, np.float32))
        return env.step_wait()[3][0]["reward_progress"]

    for face in (single, vector, parallel, shared):
        full, half = face(None), face(weights)
        assert full != 0.0
        assert half == pytest.approx(full / 2, rel=1e-12), face.__name__
    assert RewardWeights.of(weights) == RewardWeights(progress=5.0)


def test_max_episode_steps_is_the_one_truncation():
    from dbb_gym.envs.transport_env import DeformableTransportEnv

    # (gym.make's own max_episode_steps adds Gymnasium's TimeLimit, as for any env.)
    for env in (DeformableTransportEnv(scenario="static", max_episode_steps=3),
                dbb_gym.parallel_env(flat_info=False, scenario="static", max_cycles=3)):
        assert env.task.config.max_episode_steps == 3
    venv = DeformableTransportVectorEnv(2, scenario="static", max_episode_steps=3)
    venv.reset(seed=0)
    for _ in range(3):
        _, _, terminated, truncated, _ = venv.step(np.zeros((2, 5), np.float32))
    assert truncated.all() and not terminated.any()


# ---------------------------------------------------------------- layout and snapshot
def test_layout_reads_back_the_state_it_observes():
    env = gym.make(ENV_ID, scenario="random", action_mode="grippers")
    obs, _ = env.reset(seed=3)
    for _ in range(5):
        obs, *_ = env.step(env.action_space.sample())
    task = env.unwrapped.task
    layout = task.layout
    assert isinstance(layout, ObservationLayout)
    assert layout.size == env.observation_space.shape[0] == task.observation_dim
    box = layout.box(obs[None])
    st = task.core.state
    e_c, e_d, e_theta = task.snapshot.errors
    R = rotation_2d(st.yaw[0])
    np.testing.assert_allclose(box.center_error[0], R.T @ e_c[0], atol=1e-5)
    np.testing.assert_allclose(box.dims_error[0], e_d[0], atol=1e-5)
    assert box.yaw_error[0] == pytest.approx(e_theta[0], abs=1e-6)
    np.testing.assert_allclose(box.center_rate[0], R.T @ st.center_rate[0, :2], atol=1e-5)
    p_bb, v_bb = layout.grippers(obs[None])
    want = (task.core.grippers_measured[0] - st.center[0, :2]) @ R
    np.testing.assert_allclose(p_bb[0], want, atol=1e-5)
    slot = obs[layout.obstacle_slot(0, "valid")]
    assert slot.shape == (1,) and slot[0] in (0.0, 1.0)


def test_snapshot_computes_each_quantity_once_per_state():
    task = TaskBatch(TaskConfig(scenario="random", action_mode="grippers"), 2)
    task.reset(np.ones(2, bool), [np.random.default_rng(i) for i in range(2)])
    snap = task.snapshot
    assert isinstance(snap, StepSnapshot)
    assert task.snapshot is snap and snap.errors is snap.errors
    task.step(np.zeros((2, task.action_dim)))
    assert task.snapshot is not snap


#: Calls per step of each watched work (tests/call_counts.py): once where a face needs
#: it, never twice. Plain "grippers" steps apply the actions as accelerations (no eq. 9);
#: the plain PettingZoo env senses nothing (no shield rows to build).
PER_STEP = {
    "gymnasium dbb": {"obstacle states": 1, "sensing test": 1, "target errors": 1,
                      "eq. (9)": 1},
    "gymnasium dbb + shield": {"obstacle states": 1, "sensing test": 1, "target errors": 1,
                               "eq. (9)": 1},
    "gymnasium grippers": {"obstacle states": 1, "sensing test": 1, "target errors": 1},
    "gymnasium grippers + shield": {"obstacle states": 1, "sensing test": 1,
                                    "target errors": 1, "eq. (9)": 1},
    "pettingzoo": {"obstacle states": 1, "sensing test": 1, "target errors": 1},
    "pettingzoo + shield": {"obstacle states": 1, "sensing test": 1, "target errors": 1,
                            "eq. (9)": 1},
}


def test_per_step_work_is_done_once():
    assert table() == PER_STEP


def test_the_call_count_sees_compiled_kernels_and_counts_exactly():
    """The counter has teeth: two calls of the compiled eq. (9) map in a step count 2,
    one of the numpy reference counts 1, and a step that does neither counts nothing."""
    from dbb_gym.model import dbb, kernels
    from tests.call_counts import count

    rng = np.random.default_rng(0)
    numpy_args = [rng.normal(size=s) for s in [(2, 4, 2), (2, 4, 2), (2, 3), (2, 3), (2,),
                                                (2,)]]
    args = [*numpy_args, np.zeros((0, 0, 0)), 0.0]
    compiled = kernels.gripper_map

    def twice():
        compiled(*args)
        compiled(*args)

    assert count(twice, steps=2) == {"eq. (9)": 2.0}
    assert count(lambda: dbb.gripper_map(*numpy_args), steps=3)["eq. (9)"] >= 1.0
    assert count(lambda: None) == {}


def test_closed_form_eq9_map_equals_eq9():
    rng = np.random.default_rng(0)
    b, n = 5, 4
    args = [rng.normal(size=s) for s in [(b, n, 2), (b, n, 2), (b, 3), (b, 3), (b,), (b,)]]
    u = rng.normal(size=(b, 5))
    G, f = gripper_map(*args)
    want = gripper_accelerations(*args, u).reshape(b, -1)
    np.testing.assert_allclose(np.einsum("bij,bj->bi", G, u) + f, want, atol=1e-12)


def test_snapshot_map_includes_the_formation_keeping():
    task = TaskBatch(TaskConfig(scenario="random", action_mode="grippers",
                                formation_gain=2.0), 2)
    task.reset(np.ones(2, bool), [np.random.default_rng(i) for i in range(2)])
    task.step(np.random.default_rng(5).uniform(-1, 1, (2, task.action_dim)))
    G, f = task.snapshot.gripper_map
    u = np.random.default_rng(6).normal(size=(2, 5))
    want = task.core.gripper_accelerations(u).reshape(2, -1)
    np.testing.assert_allclose(np.einsum("bij,bj->bi", G, u) + f, want, atol=1e-12)


# ---------------------------------------------------------------- policies and shield
@pytest.mark.parametrize("mode", ["dbb", "grippers"])
def test_nominal_policy_is_the_controller_through_the_model(mode):
    env = gym.make(ENV_ID, scenario="dynamic", action_mode=mode)
    obs, _ = env.reset(seed=1)
    for _ in range(10):
        obs, *_ = env.step(env.action_space.sample() * 0.1)
    task = env.unwrapped.task
    u = NominalController(task.template.gains)(task.core.state, task.core.targets)
    if mode == "dbb":
        want = u[0] / task.scale
    else:
        G, f = task.snapshot.gripper_map
        want = (G[0] @ u[0] + f[0] - task.core.formation_correction()[0].ravel()) \
            / task.gripper_scale
    got = NominalPolicy(env).predict(obs)[0]
    np.testing.assert_allclose(got, np.clip(want, -1, 1), atol=2e-4)


def test_decentralised_nominal_equals_the_centralised_one():
    penv = dbb_gym.parallel_env(flat_info=False, scenario="static")
    obs, _ = penv.reset(seed=0)
    central = NominalPolicy(gym.make(ENV_ID, scenario="static", action_mode="grippers"))
    joint = central.predict(penv.state())[0]
    local = DecentralisedNominalPolicy(penv)
    got = np.concatenate([local.predict(obs[a])[0] for a in penv.possible_agents])
    np.testing.assert_allclose(got, joint, atol=1e-6)


def test_shield_follows_a_new_sheet(monkeypatch):
    """Random material redraws the sheet at reset: the shield filters with its model."""
    from dbb_gym.cbf.filter import CBFQPFilter

    given = []
    original = CBFQPFilter.filter_checked  # the shield's call

    def spy(self, *args, **kwargs):
        given.append(args[7] if len(args) > 7 else kwargs.get("models"))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(CBFQPFilter, "filter_checked", spy)
    generator = RandomScenarioGenerator(random_material=True)
    env = CBFSafetyFilter(gym.make(ENV_ID, scenario=generator), timing=False)
    models = set()
    for seed in range(3):
        env.reset(seed=seed)
        env.step(np.zeros(5, np.float32))
        assert given[-1] == [env.task.model]
        models.add(env.task.model.interaction_matrix.tobytes())
    assert len(models) == 3


def test_shield_pickles_and_validates():
    env = CBFSafetyFilter(gym.make(ENV_ID, scenario="static"), timing=False)
    env.reset(seed=0)
    clone = pickle.loads(pickle.dumps(env))
    a = np.full(5, 0.5, np.float32)
    np.testing.assert_array_equal(clone.step(a)[0], env.step(a)[0])
    with pytest.raises(ValueError, match="residual"):
        Shield(env.task, residual="both")


# ---------------------------------------------------------------- import layers
LAYERS = [
    ("dbb_gym._validation", "dbb_gym._extras"),
    ("dbb_gym.sim",),
    ("dbb_gym.model",),
    ("dbb_gym.control", "dbb_gym.cbf"),
    ("dbb_gym.scenarios",),
    ("dbb_gym.engine",),
    ("dbb_gym._arguments", "dbb_gym.lagrangian"),
    ("dbb_gym.policies",),
    ("dbb_gym.envs",),
    ("dbb_gym.safety", "dbb_gym.marl", "dbb_gym.training"),
    ("dbb_gym.rllib", "dbb_gym.benchmarl"),
    ("dbb_gym",),
    ("dbb_gym.evaluation",),
    ("dbb_gym.figures",),
    ("dbb_gym.analysis",),
    ("dbb_gym.bench", "dbb_gym.main_job"),
    ("dbb_gym.cli",),
]


def layer_of(module):
    """The layer of a module: that of the longest prefix in LAYERS."""
    best, level = -1, None
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, level = len(p), i
    return level


def every_import(path, module):
    """Every module an ``import`` anywhere in the file names, with its line: function level
    too, relative imports resolved, and ``from P import name`` as both P and P.name (name
    may be a module)."""
    import ast

    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1] + ([base] if base else []))
            yield node.lineno, base
            for alias in node.names:  # ``from dbb_gym import safety`` imports a module
                yield node.lineno, f"{base}.{alias.name}"
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name


def upward_imports(root):
    upward = []
    for path in sorted(root.rglob("*.py")):
        module = ".".join(("dbb_gym", *path.relative_to(root).with_suffix("").parts))
        module = module.removesuffix(".__init__")
        own = layer_of(module)
        for line, target in every_import(path, module):
            level = layer_of(target)
            # The root package is the face every import runs (it registers the env and
            # imports nothing of its own at module level): not a layer to point at.
            if target == "dbb_gym" or level is None:
                continue
            if level > own:
                upward.append(f"{path.relative_to(root)}:{line} {module} -> {target}")
    return upward


def test_no_module_imports_a_layer_above_its_own():
    """docs/design.md §0: every import, at any depth of the file, runs down (or within)."""
    from pathlib import Path

    assert not upward_imports(Path(dbb_gym.__file__).parent)


def test_the_layer_check_finds_a_planted_upward_import(tmp_path):
    """The check has teeth: a function-level import of a higher layer is found."""
    import shutil
    from pathlib import Path

    root = tmp_path / "dbb_gym"
    shutil.copytree(Path(dbb_gym.__file__).parent, root,
                    ignore=shutil.ignore_patterns("__pycache__"))
    planted = root / "model" / "dbb.py"
    planted.write_text(planted.read_text() + "\n\ndef _late():\n"
                       "    from dbb_gym.envs import vector_env  # noqa\n")
    assert [u for u in upward_imports(root) if "model/dbb.py" in u]


def test_the_documented_observation_table_is_the_layout():
    """The env docstring's table lists the box fields at the layout's indices, in order."""
    import re

    from dbb_gym.engine.layout import BOX_FIELDS
    from dbb_gym.envs.transport_env import DeformableTransportEnv

    documented = []
    for match in re.finditer(r"^\s*\| (\d+)(?:-(\d+))? \|", DeformableTransportEnv.__doc__,
                             re.M):
        start = int(match.group(1))
        stop = int(match.group(2) or start) + 1
        documented.append((start, stop))
    want = [(part.start, part.stop) for part in BOX_FIELDS.values()]
    assert documented == want


@pytest.mark.parametrize("mode", ["dbb", "grippers"])
@pytest.mark.parametrize("shielded", [False, True])
def test_a_masked_step_holds_the_masked_environments(mode, shielded):
    """What a next-step autoreset runs: the held environments keep their state exactly
    (noise draws included: position noise on), the others step as in an unmasked batch."""
    from dbb_gym.engine.shield import ShieldConfig
    from dbb_gym.scenarios import preset

    scenario = preset("realistic")  # position noise and obstacles
    tasks = [TaskBatch(scenario=scenario, action_mode=mode, num_obstacles=3, num_envs=3)
             for _ in range(2)]
    for task in tasks:
        if shielded:
            ShieldConfig().build(task)
        task.reset(np.ones(3, bool), [np.random.default_rng(i) for i in range(3)])
    rng = np.random.default_rng(5)
    held = np.array([False, True, False])
    masked, full = tasks
    for _ in range(4):
        actions = rng.uniform(-1, 1, (3, masked.action_dim))
        before = masked.observation(), masked.core.time.copy(), masked._steps.copy()
        reward, terminated, truncated = masked.step(actions, env_mask=~held)
        reward_full, *_ = full.step(actions)
        after = masked.observation()
        np.testing.assert_array_equal(after[held], before[0][held])
        np.testing.assert_array_equal(after[~held], full.observation()[~held])
        np.testing.assert_array_equal(reward[~held], reward_full[~held])
        assert (reward[held] == 0).all() and not (terminated | truncated)[held].any()
        assert (masked.applied[held] == 0).all() and (masked.core.time[held] ==
                                                        before[1][held]).all()
        assert (masked._steps[held] == before[2][held]).all()
        full.reset(held, [np.random.default_rng(1)] * 3)  # keep env 1 of both alike
        masked.reset(held, [np.random.default_rng(1)] * 3)
