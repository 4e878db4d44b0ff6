"""dbb_gym: multirobot transport of deformable sheets as benchmark environments.

Reference implementation of "Multirobot transport of deformable objects with collision
avoidance" (deformable bounding box model, identification, nominal controllers and
CBF-QP safety filter) on a simulated mass-spring-damper sheet. Importing the package
registers ``dbb_gym/DeformableTransport-v0``.
"""

from typing import Any

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

#: The Gymnasium id of the transport task (``gym.make(ENV_ID, scenario=...)``).
ENV_ID = "dbb_gym/DeformableTransport-v0"

if ENV_ID not in registry:
    register(
        id=ENV_ID,
        entry_point="dbb_gym.envs.transport_env:DeformableTransportEnv",
        vector_entry_point="dbb_gym.envs.vector_entry:make_vector_env",
        # Episodes end at the scenario's own duration (truncation inside the env);
        # pass max_episode_steps to gym.make for shorter ones.
        max_episode_steps=None,
        disable_env_checker=False,
    )


def parallel_env(**kwargs: Any) -> Any:
    """PettingZoo ParallelEnv of the task, one agent per gripper (see :mod:`dbb_gym.marl`)."""
    from dbb_gym.marl import parallel_env as make

    return make(**kwargs)


def set_num_threads(count: int | None = None) -> int:
    """Threads for the batched compiled kernels (physics, filter, gatekeeper); the count set.

    ``None``: ``DBB_GYM_NUM_THREADS`` if set, else the cores this process may run on
    (:func:`dbb_gym.sim.kernels.set_num_threads`). Results do not depend on it.
    """
    from dbb_gym.sim.kernels import set_num_threads as set_threads

    return set_threads(count)


def get_num_threads() -> int:
    """The threads the batched compiled kernels run on now."""
    from dbb_gym.sim.kernels import get_num_threads as get_threads

    return get_threads()
