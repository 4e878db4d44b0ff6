"""Top and side views of a transport task, as RGB frames (matplotlib, Agg)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym._extras import require
from dbb_gym.model.dbb import rotation_2d


class Renderer:
    """Draws one environment of a :class:`~dbb_gym.engine.task.TaskBatch`.

    Like the paper's figures: the mesh, its bounding box, the target box, grippers,
    obstacles with their safety spheres, and the sensing range.
    """

    def __init__(self, width: int = 720, height: int = 560) -> None:
        require("matplotlib", "viz", "rendering")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.figure = Figure(figsize=(width / 80, height / 80), dpi=80)
        self.canvas = FigureCanvasAgg(self.figure)
        self.top, self.side = self.figure.subplots(2, 1, gridspec_kw={"height_ratios": [3, 1]})
        self._window: Any = None

    def frame(self, task: Any, env: int = 0) -> NDArray[np.uint8]:
        """``(H, W, 3)`` picture of environment ``env``."""
        from matplotlib.patches import Circle, Polygon

        core = task.core
        st, sc = core.state, core.scenarios[env]
        nodes = core.sim.nodes[env]
        top, side = self.top, self.side
        top.clear()
        side.clear()
        unit = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) / 2
        box = unit * st.dims[env, :2] @ rotation_2d(st.yaw[env]).T + st.center[env, :2]
        goal = unit * np.asarray(sc.target.dims[:2]) @ rotation_2d(sc.target.yaw).T + \
            np.asarray(sc.target.position)
        top.add_patch(Polygon(goal, closed=True, fill=False, ec="tab:green", ls="--",
                              label="target"))
        top.add_patch(Polygon(box, closed=True, fill=False, ec="tab:blue", label="bounding box"))
        top.plot(nodes[:, 0], nodes[:, 1], ".", ms=2, color="tab:blue")
        grip = core.sim.gripper_positions[env]
        top.plot(grip[:, 0], grip[:, 1], "o", color="tab:orange", ms=6, label="grippers")
        pos, _, sensed = core.obstacle_states()
        for j in np.flatnonzero(core.obstacles.valid[env]):
            q, rho, D = pos[env, j], core.radii[env, j], core.safety_distances[env, j]
            top.add_patch(Circle((q[0], q[1]), rho, color="saddlebrown",
                                 alpha=0.8 if sensed[env, j] else 0.35))
            top.add_patch(Circle((q[0], q[1]), D, fill=False, ec="saddlebrown", ls=":"))
            side.add_patch(Circle((q[0], q[2]), rho, color="saddlebrown", alpha=0.6))
        top.add_patch(Circle((st.center[env, 0], st.center[env, 1]), sc.sensing_range,
                             fill=False, ec="tab:orange", ls="-.", lw=0.6))
        span = np.concatenate([box, goal, [np.asarray(sc.start_position)]])
        lo, hi = span.min(axis=0) - 2.0, span.max(axis=0) + 2.0
        top.set_xlim(lo[0], hi[0])
        top.set_ylim(lo[1], hi[1])
        top.set_aspect("equal")
        top.legend(loc="upper left", fontsize=7)
        top.set_title(f"t = {core.time[env]:.1f} s   min clearance "
                      f"{core.clearance()[env]:+.2f} m", fontsize=9)
        side.plot(nodes[:, 0], nodes[:, 2], ".", ms=2, color="tab:blue")
        side.set_xlim(lo[0], hi[0])
        side.set_ylim(0.0, sc.sheet.gripper_height * 1.2)
        side.set_aspect("equal")
        side.set_xlabel("x (m)")
        self.canvas.draw()
        rgba = np.asarray(self.canvas.buffer_rgba())
        return rgba[..., :3].copy()

    def show(self, frame: NDArray[np.uint8]) -> None:
        """Display a frame in a window (the ``"human"`` render mode)."""
        import matplotlib.pyplot as plt

        if self._window is None:
            plt.ion()
            fig, ax = plt.subplots(figsize=(frame.shape[1] / 80, frame.shape[0] / 80), dpi=80)
            ax.axis("off")
            self._window = (fig, ax.imshow(frame))
        fig, image = self._window
        image.set_data(frame)
        fig.canvas.draw_idle()
        plt.pause(0.001)

    def close(self) -> None:
        """Close the human window, if any."""
        if self._window is not None:
            import matplotlib.pyplot as plt

            plt.close(self._window[0])
            self._window = None


class RenderingMixin:
    """``render``, ``close`` and pickling for the environments that hold a ``task``.

    Expects ``self.task`` (a :class:`~dbb_gym.engine.task.TaskBatch`), ``self.render_mode``
    and ``self._renderer`` (initially ``None``). The renderer is a matplotlib figure, so it
    is left out of pickles and rebuilt on demand.
    """

    task: Any
    render_mode: str | None
    _renderer: Renderer | None

    def render(self) -> NDArray[np.uint8] | None:
        if self.render_mode is None:
            import gymnasium as gym

            gym.logger.warn("render() called without a render_mode")
            return None
        if self._renderer is None:
            self._renderer = Renderer()
        frame = self._renderer.frame(self.task)
        if self.render_mode == "human":
            self._renderer.show(frame)
            return None
        return frame

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state
