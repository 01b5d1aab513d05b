"""``riskmap animate``: frames at least 600 px wide, with a legend and a scale bar, on a real closed-loop episode."""

from __future__ import annotations

import pytest

from tests.sim.sweep_helpers import hand_shard

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def closed_run(tmp_path_factory):
    from sim.config import RunConfig
    from sim.engine import runner

    root = tmp_path_factory.mktemp("animate")
    shard = hand_shard(root / "s.tfrecord", n=1)
    episodes = runner.run([str(shard)], root / "run", RunConfig(methods=("noap",), protocols=("closed_loop",)),
                          progress=False)
    assert (episodes["status"] == "ok").all(), episodes["error"].tolist()
    return root / "run", f"{episodes['scenario_id'].iloc[0]}__noap__closed_loop__s0"


def test_a_frame_is_wide_with_a_legend_and_a_scale_bar(closed_run):
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    from sim.animate import animation_frame

    run_dir, key = closed_run
    figure = animation_frame(run_dir, key, step=5)
    width_px = figure.get_size_inches()[0] * figure.dpi
    assert width_px >= 600
    assert figure.legends and "ego" in [t.get_text() for t in figure.legends[0].get_texts()]
    bars = [a for ax in figure.axes for a in ax.artists if isinstance(a, AnchoredSizeBar)]
    assert len(bars) == 1 and bars[0].txt_label.get_text().endswith(" m")
    small = animation_frame(run_dir, key, step=5, dpi=55, width_px=300)  # the report once drew 330 px frames
    assert small.get_size_inches()[0] * small.dpi >= 600


def test_the_gif_is_at_least_600_px_wide(closed_run, tmp_path):
    from PIL import Image

    from sim.animate import animate_episode

    run_dir, key = closed_run
    out = animate_episode(run_dir, key, tmp_path / "a.gif", every=20)
    with Image.open(out) as image:
        assert image.size[0] >= 600


def test_the_ground_truth_field_is_rebuilt_from_the_episode_arrays_and_drawn_under_the_scene(closed_run):
    import numpy as np
    from matplotlib.image import AxesImage

    from scenarios.womd import iter_scenarios
    from sim.animate import animation_frame, episode_arrays_path
    from sim.protocols.closed_loop import episode_truth

    run_dir, key = closed_run
    data = np.load(episode_arrays_path(run_dir, key), allow_pickle=False)
    assert "risk_field_u8" not in data.files  # the episode no longer builds the (K, H, W) field itself
    (scenario,) = list(iter_scenarios(str(run_dir.parent / "s.tfrecord")))
    truth = episode_truth(data, scenario)
    # the same recorded scene the episode labelled: its risk at the ego, bit for bit
    np.testing.assert_array_equal(truth.risk_at(data["ego_xy_m"], data["t_s"]), data["risk_at_ego"])
    assert truth.time_indexed.values.shape[0] == data["t_s"].shape[0]
    with_scene = animation_frame(run_dir, key, step=5, scenario=scenario)
    without = animation_frame(run_dir, key, step=5)
    assert any(isinstance(a, AxesImage) for ax in with_scene.axes for a in ax.get_children())
    assert not any(isinstance(a, AxesImage) for ax in without.axes for a in ax.get_children())
