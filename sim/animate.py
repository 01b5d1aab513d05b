"""``riskmap animate``: one closed-loop episode frame by frame (matplotlib animation, pillow writer for GIFs).

Reads ``RUN_DIR/sumo/<episode key>/episode.npz`` (written by the closed loop): the ego (blue), the
traffic (grey; light where the ego cannot see it), hidden agents (red outline; filled once seen), the
field of view (the rays' free-space polygon) and the ground-truth risk field's time slice underneath,
with the risk at the ego in the title.
"""

from __future__ import annotations

from pathlib import Path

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


def animate_episode(run_dir: str | Path, key: str, out: str | Path, fps: int = 10, every: int = 1) -> Path:
    """Write the animation of episode ``key`` to ``out`` (``.gif`` through pillow, ``.mp4`` through ffmpeg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FFMpegWriter, FuncAnimation, PillowWriter
    from matplotlib.patches import Polygon

    data = np.load(episode_arrays_path(run_dir, key), allow_pickle=False)
    t_s, ego_xy, ego_yaw = data["t_s"], data["ego_xy_m"], data["ego_yaw_rad"]
    agent_xy, agent_yaw, valid, visible = data["agent_xy_m"], data["agent_yaw_rad"], data["agent_valid"], \
        data["agent_visible"]
    hidden = data["agent_hidden"]
    sizes = np.column_stack([data["agent_length_m"], data["agent_width_m"]])  # (A, 2)
    ego_size = data["ego_size_m"]
    rays = data["fov_distance_m"]  # (T, R)
    fov_rad, num_rays = float(data["fov_rad"]), int(data["fov_num_rays"])
    field = data.get("risk_field_u8", None)
    lo = ego_xy.min(axis=0) - 40.0
    hi = ego_xy.max(axis=0) + 40.0

    figure, axes = plt.subplots(figsize=(6, 6), dpi=80)
    frames = list(range(0, t_s.shape[0], max(int(every), 1)))

    def box(xy: np.ndarray, yaw: float, size: np.ndarray) -> np.ndarray:
        return box_corners(np.array([[xy[0], xy[1], yaw, size[0], size[1]]]))[0]

    def draw(i: int) -> None:
        axes.clear()
        axes.set_xlim(lo[0], hi[0])
        axes.set_ylim(lo[1], hi[1])
        axes.set_aspect("equal")
        if field is not None:
            gx, gy, res = data["risk_grid"]
            times = data["risk_times_s"]
            k = int(np.argmin(np.abs(times - t_s[i])))
            h, w = field.shape[1:]
            axes.imshow(field[k] / 255.0, origin="lower", extent=(gx, gx + w * res, gy, gy + h * res), cmap="Reds",
                        vmin=0, vmax=1, alpha=0.6)
        start = ego_yaw[i] - (0.0 if fov_rad >= 2 * np.pi - 1e-9 else fov_rad / 2)
        angles = start + np.linspace(0.0, fov_rad, num_rays, endpoint=fov_rad < 2 * np.pi - 1e-9)
        fov = ego_xy[i] + rays[i][:, None] * np.column_stack([np.cos(angles), np.sin(angles)])
        axes.add_patch(Polygon(fov, closed=True, facecolor="gold", alpha=0.15, edgecolor="none"))
        for a in np.flatnonzero(valid[:, i]):
            corners = box(agent_xy[a, i], agent_yaw[a, i], sizes[a])
            if hidden[a]:
                axes.add_patch(Polygon(corners, closed=True, facecolor="red" if visible[a, i] else "none",
                                       edgecolor="red", linewidth=1.5))
            else:
                axes.add_patch(Polygon(corners, closed=True, facecolor="dimgrey" if visible[a, i] else "lightgrey",
                                       edgecolor="black", linewidth=0.5))
        axes.add_patch(Polygon(box(ego_xy[i], ego_yaw[i], ego_size), closed=True, facecolor="royalblue",
                               edgecolor="navy"))
        axes.plot(ego_xy[: i + 1, 0], ego_xy[: i + 1, 1], color="royalblue", linewidth=1)
        axes.set_title(f"{key}\nt = {t_s[i]:.1f} s   risk at ego = {data['risk_at_ego'][i]:.2f}", fontsize=8)

    animation = FuncAnimation(figure, draw, frames=frames, interval=1000 / fps)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = FFMpegWriter(fps=fps) if out.suffix.lower() == ".mp4" else PillowWriter(fps=fps)
    animation.save(str(out), writer=writer)
    plt.close(figure)
    return out
