"""``riskmap animate``: one closed-loop episode frame by frame (matplotlib animation, pillow writer for GIFs).

Reads ``RUN_DIR/sumo/<episode key>/episode.npz`` (written by the closed loop): the ego (blue), the
traffic (grey; light where the ego cannot see it), hidden agents (red outline; filled once seen), the
field of view (the rays' free-space polygon), with the risk at the ego in the title. Given the episode's
scenario, it also draws the lanes, road edges and static occluders (buildings, parked cars), so a reader sees
why an agent is hidden, and the ground-truth risk field's time slice underneath (rebuilt from the episode's
arrays and the scene: ``sim.protocols.closed_loop.episode_risk_field``; arrays written before carry the field).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from scenarios.visibility import box_corners


def episode_arrays_path(run_dir: str | Path, key: str) -> Path:
    """The arrays file of episode ``key`` in ``run_dir``; ValueError listing the episodes that have one."""
    root = Path(run_dir) / "sumo"
    path = root / key / "episode.npz"
    if not path.is_file():
        known = sorted(p.parent.name for p in root.glob("*/episode.npz")) if root.is_dir() else []
        raise ValueError(f"{run_dir}: no closed-loop arrays for episode {key!r}; episodes with arrays: "
                         f"{', '.join(known[:10]) or 'none'}{' ...' if len(known) > 10 else ''}")
    return path


SCALE_BAR_STEPS_M = (5.0, 10.0, 20.0, 50.0, 100.0, 200.0)
"""Scale bar lengths to choose from: the largest at most a fifth of the view's width."""


def animate_episode(run_dir: str | Path, key: str, out: str | Path, fps: int = 10, every: int = 1,
                    scenario: Any = None, dpi: int = 100, width_px: int = 720) -> Path:
    """Write the animation of episode ``key`` to ``out`` (``.gif`` through pillow, ``.mp4`` through ffmpeg).

    ``scenario`` (the episode's ``scenarios.model.Scenario``) adds its lanes, road edges and occluders, and the
    ground-truth risk field.
    Each frame is ``width_px`` wide (at least 600) at ``dpi``: the map with a scale bar, the legend beside it.
    """
    import matplotlib.pyplot as plt
    from matplotlib.animation import FFMpegWriter, FuncAnimation, PillowWriter

    figure, draw, frames = _animation(run_dir, key, scenario, dpi, width_px, every)
    animation = FuncAnimation(figure, draw, frames=frames, interval=1000 / fps)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = FFMpegWriter(fps=fps) if out.suffix.lower() == ".mp4" else PillowWriter(fps=fps)
    animation.save(str(out), writer=writer)
    plt.close(figure)
    return out


def animation_frame(run_dir: str | Path, key: str, step: int = 0, scenario: Any = None, dpi: int = 100,
                    width_px: int = 720) -> Any:
    """One frame of ``animate_episode`` (step ``step``) as a matplotlib figure, e.g. to save as a PNG."""
    figure, draw, _ = _animation(run_dir, key, scenario, dpi, width_px, 1)
    draw(step)
    return figure


def _animation(run_dir: str | Path, key: str, scenario: Any, dpi: int, width_px: int, every: int
               ) -> tuple[Any, Any, list[int]]:
    """(figure, draw(step), frame steps) of episode ``key``: the static layer drawn, ``draw`` adds a step's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    width_px = max(int(width_px), 600)
    data = np.load(episode_arrays_path(run_dir, key), allow_pickle=False)
    t_s, ego_xy, ego_yaw = data["t_s"], data["ego_xy_m"], data["ego_yaw_rad"]
    agent_xy, agent_yaw, valid, visible = data["agent_xy_m"], data["agent_yaw_rad"], data["agent_valid"], \
        data["agent_visible"]
    hidden = data["agent_hidden"]
    sizes = np.column_stack([data["agent_length_m"], data["agent_width_m"]])  # (A, 2)
    ego_size = data["ego_size_m"]
    rays = data["fov_distance_m"]  # (T, R)
    fov_rad, num_rays = float(data["fov_rad"]), int(data["fov_num_rays"])
    field, field_times, field_grid = data.get("risk_field_u8", None), data.get("risk_times_s"), data.get("risk_grid")
    if field is None and scenario is not None:  # the episode keeps what rebuilds its ground-truth field
        from sim.protocols.closed_loop import episode_risk_field

        rebuilt = episode_risk_field(data, scenario)
        if rebuilt is not None:
            field, field_times, field_grid = rebuilt
    lo = ego_xy.min(axis=0) - 40.0
    hi = ego_xy.max(axis=0) + 40.0

    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    road_map = scenario.road_map if scenario is not None else None
    legend = [Patch(facecolor="royalblue", edgecolor="navy", label="ego"),
              Patch(facecolor="dimgrey", edgecolor="black", label="seen traffic"),
              Patch(facecolor="lightgrey", edgecolor="black", label="unseen traffic"),
              Patch(facecolor="none", edgecolor="red", label="hidden agent (unseen)"),
              Patch(facecolor="red", edgecolor="red", label="hidden agent (seen)"),
              Patch(facecolor="gold", alpha=0.3, label="field of view")]
    if field is not None:
        legend.append(Patch(facecolor=plt.get_cmap("Reds")(0.7), alpha=0.6, label="ground-truth risk (0-1)"))
    if road_map is not None:
        legend += [Line2D([], [], color="0.75", linewidth=0.8, label="lane centre"),
                   Patch(facecolor="saddlebrown", alpha=0.6, label="occluder")]
    # the map on the left (square), the legend in the column beside it
    span_x, span_y = float(hi[0] - lo[0]), float(hi[1] - lo[1])
    height_px = min(max(0.68 * width_px * span_y / max(span_x, 1e-6) / 0.86, 0.5 * width_px), 1.2 * width_px)
    figure = plt.figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi)
    axes = figure.add_axes((0.02, 0.03, 0.68, 0.86))
    frames = list(range(0, t_s.shape[0], max(int(every), 1)))

    def box(xy: np.ndarray, yaw: float, size: np.ndarray) -> np.ndarray:
        return box_corners(np.array([[xy[0], xy[1], yaw, size[0], size[1]]]))[0]

    # The static layer (map, limits, legend, the risk image) is drawn once; each frame replaces the rest.
    axes.set_xlim(lo[0], hi[0])
    axes.set_ylim(lo[1], hi[1])
    axes.set_aspect("equal")
    axes.set_xticks([])  # tick labels would be most of each frame's drawing time
    axes.set_yticks([])
    if road_map is not None:
        from matplotlib.collections import LineCollection, PatchCollection

        axes.add_collection(LineCollection([lane.xyz_m[:, :2] for lane in road_map.lanes], colors="0.75",
                                           linewidths=0.8, zorder=0))
        axes.add_collection(LineCollection([edge.xyz_m[:, :2] for edge in road_map.road_edges], colors="0.3",
                                           linewidths=1.0, zorder=0))
        axes.add_collection(PatchCollection([Polygon(o.polygon_m[:, :2], closed=True) for o in road_map.occluders],
                                            facecolor="saddlebrown", alpha=0.6, edgecolor="none", zorder=1))
    figure.legend(handles=legend, loc="center left", bbox_to_anchor=(0.71, 0.5), fontsize=9, frameon=False)
    bar_m = max([m for m in SCALE_BAR_STEPS_M if m <= span_x / 5] or [SCALE_BAR_STEPS_M[0]])
    axes.add_artist(AnchoredSizeBar(axes.transData, bar_m, f"{bar_m:g} m", "lower left", pad=0.4, frameon=True,
                                    size_vertical=span_x / 150, fontproperties={"size": 9}))
    image = None
    if field is not None:
        gx, gy, res = field_grid
        h, w = field.shape[1:]
        image = axes.imshow(field[0] / 255.0, origin="lower", extent=(gx, gx + w * res, gy, gy + h * res),
                            cmap="Reds", vmin=0, vmax=1, alpha=0.6, zorder=0.5)
        axes.set_xlim(lo[0], hi[0])
        axes.set_ylim(lo[1], hi[1])
    dynamic: list = []

    def draw(i: int) -> None:
        while dynamic:
            dynamic.pop().remove()
        if image is not None:
            k = int(np.argmin(np.abs(field_times - t_s[i])))
            image.set_data(field[k] / 255.0)
        start = ego_yaw[i] - (0.0 if fov_rad >= 2 * np.pi - 1e-9 else fov_rad / 2)
        angles = start + np.linspace(0.0, fov_rad, num_rays, endpoint=fov_rad < 2 * np.pi - 1e-9)
        fov = ego_xy[i] + rays[i][:, None] * np.column_stack([np.cos(angles), np.sin(angles)])
        dynamic.append(axes.add_patch(Polygon(fov, closed=True, facecolor="gold", alpha=0.15, edgecolor="none")))
        for a in np.flatnonzero(valid[:, i]):
            corners = box(agent_xy[a, i], agent_yaw[a, i], sizes[a])
            if hidden[a]:
                patch = Polygon(corners, closed=True, facecolor="red" if visible[a, i] else "none",
                                edgecolor="red", linewidth=1.5)
            else:
                patch = Polygon(corners, closed=True, facecolor="dimgrey" if visible[a, i] else "lightgrey",
                                edgecolor="black", linewidth=0.5)
            dynamic.append(axes.add_patch(patch))
        dynamic.append(axes.add_patch(Polygon(box(ego_xy[i], ego_yaw[i], ego_size), closed=True,
                                              facecolor="royalblue", edgecolor="navy")))
        dynamic.extend(axes.plot(ego_xy[: i + 1, 0], ego_xy[: i + 1, 1], color="royalblue", linewidth=1))
        axes.set_title(f"{key}\nt = {t_s[i]:.1f} s   risk at ego = {data['risk_at_ego'][i]:.2f}", fontsize=9)

    return figure, draw, frames
