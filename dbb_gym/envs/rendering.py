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
    obstacles with their safety spheres, and the sensing range. The artists are made once
    and updated for each frame; the view stays fixed while the box is inside it, so the
    axes, ticks and target are drawn once into a background and each frame redraws only
    what moves over it (blitting): a full redraw costs several times a frame.
    """

    def __init__(self, width: int = 720, height: int = 560) -> None:
        require("matplotlib", "viz", "rendering")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Circle, Polygon

        self.figure = Figure(figsize=(width / 80, height / 80), dpi=80)
        self.canvas = FigureCanvasAgg(self.figure)
        self.top, self.side = self.figure.subplots(2, 1, gridspec_kw={"height_ratios": [3, 1]})
        self._window: Any = None
        top, side = self.top, self.side
        square = np.zeros((4, 2))
        self.goal = top.add_patch(Polygon(square, closed=True, fill=False, ec="tab:green",
                                          ls="--", label="target"))
        self.box = top.add_patch(Polygon(square, closed=True, fill=False, ec="tab:blue",
                                         label="bounding box"))
        (self.mesh_top,) = top.plot([], [], ".", ms=2, color="tab:blue")
        (self.grippers,) = top.plot([], [], "o", color="tab:orange", ms=6, label="grippers")
        self.sensing = top.add_patch(Circle((0, 0), 1.0, fill=False, ec="tab:orange", ls="-.",
                                            lw=0.6))
        (self.mesh_side,) = side.plot([], [], ".", ms=2, color="tab:blue")
        self.obstacles: list[tuple[Any, Any, Any]] = []  # (body, safety sphere, side view)
        top.set_aspect("equal")
        side.set_aspect("equal")
        side.set_xlabel("x (m)")
        top.legend(loc="upper left", fontsize=7)
        self.title = top.set_title("", fontsize=9)
        self._moving: list[Any] = [self.box, self.mesh_top, self.grippers, self.sensing,
                                   self.mesh_side, self.title]
        for artist in self._moving:
            artist.set_animated(True)
        self._view: tuple[float, ...] | None = None  # (limits, target) of the background
        self._background: Any = None

    def _obstacle_artists(self, count: int) -> None:
        """At least ``count`` obstacle artists (made on first need, then reused)."""
        from matplotlib.patches import Circle

        while len(self.obstacles) < count:
            artists = (
                self.top.add_patch(Circle((0, 0), 1.0, color="saddlebrown")),
                self.top.add_patch(Circle((0, 0), 1.0, fill=False, ec="saddlebrown", ls=":")),
                self.side.add_patch(Circle((0, 0), 1.0, color="saddlebrown", alpha=0.6)))
            for artist in artists:
                artist.set_animated(True)
            self.obstacles.append(artists)
            self._moving.extend(artists)

    def _fix_view(self, box: NDArray[np.float64], goal: NDArray[np.float64], sc: Any) -> None:
        """Keep the view while the box is well inside it.

        Else frame start, box and target anew and draw the background (axes, ticks,
        target) once.
        """
        if self._view is not None:
            x0, x1, y0, y1 = self._view[:4]
            inside = (box[:, 0].min() > x0 + 0.5 and box[:, 0].max() < x1 - 0.5
                      and box[:, 1].min() > y0 + 0.5 and box[:, 1].max() < y1 - 0.5)
            if inside and self._view[4:] == tuple(goal.ravel()):
                return
        span = np.concatenate([box, goal, [np.asarray(sc.start_position)]])
        lo, hi = span.min(axis=0) - 2.0, span.max(axis=0) + 2.0
        self.top.set_xlim(lo[0], hi[0])
        self.top.set_ylim(lo[1], hi[1])
        self.side.set_xlim(lo[0], hi[0])
        self.side.set_ylim(0.0, sc.sheet.gripper_height * 1.2)
        self.goal.set_xy(goal)
        self.canvas.draw()  # everything not animated: the background
        self._background = self.canvas.copy_from_bbox(self.figure.bbox)
        self._view = (lo[0], hi[0], lo[1], hi[1], *goal.ravel())

    def frame(self, task: Any, env: int = 0) -> NDArray[np.uint8]:
        """``(H, W, 3)`` picture of environment ``env``."""
        core = task.core
        st, sc = core.state, core.scenarios[env]
        nodes = core.sim.nodes[env]
        unit = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) / 2
        box = unit * st.dims[env, :2] @ rotation_2d(st.yaw[env]).T + st.center[env, :2]
        goal = unit * np.asarray(sc.target.dims[:2]) @ rotation_2d(sc.target.yaw).T + \
            np.asarray(sc.target.position)
        pos, _, sensed = core.obstacle_states()
        valid = np.flatnonzero(core.obstacles.valid[env])
        self._obstacle_artists(len(valid))
        self._fix_view(box, goal, sc)
        self.box.set_xy(box)
        self.mesh_top.set_data(nodes[:, 0], nodes[:, 1])
        self.mesh_side.set_data(nodes[:, 0], nodes[:, 2])
        grip = core.sim.gripper_positions[env]
        self.grippers.set_data(grip[:, 0], grip[:, 1])
        self.sensing.set_center((st.center[env, 0], st.center[env, 1]))
        self.sensing.set_radius(sc.sensing_range)
        for k, (body, sphere, profile) in enumerate(self.obstacles):
            shown = k < len(valid)
            for artist in (body, sphere, profile):
                artist.set_visible(shown)
            if shown:
                j = valid[k]
                q, rho = pos[env, j], core.radii[env, j]
                body.set_center((q[0], q[1]))
                body.set_radius(rho)
                body.set_alpha(0.8 if sensed[env, j] else 0.35)
                sphere.set_center((q[0], q[1]))
                sphere.set_radius(core.safety_distances[env, j])
                profile.set_center((q[0], q[2]))
                profile.set_radius(rho)
        self.title.set_text(f"t = {core.time[env]:.1f} s   min clearance "
                            f"{core.clearance()[env]:+.2f} m")
        self.canvas.restore_region(self._background)
        for artist in self._moving:
            if artist.get_visible():
                self.figure.draw_artist(artist)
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
        """The current frame (``"rgb_array"``: an ``(H, W, 3)`` uint8 array) or ``None``."""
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
        """Close the renderer's window or figure."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state
