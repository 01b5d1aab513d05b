"""Vehicles driven through the converted real record in SUMO stay on the WOMD centre lines."""

from __future__ import annotations

import numpy as np
import pytest

from scenarios import geometry

pytestmark = pytest.mark.sumo


def _drive(womd_net, womd_scenario, lane_chain: list[int], speed_mps: float = 8.0
           ) -> tuple[np.ndarray, list[str]]:
    """Drive one vehicle along a WOMD lane chain.

    Returns:
        (N,) distances [m] of its box centre to the chain's centre line, and the SUMO lanes it used.
    """
    from sim.sumo import SumoSimulation

    lanes = womd_scenario.road_map.lane_by_id
    refs = [womd_net.lane_map.to_sumo(i) for i in lane_chain]
    route = [r.edge_id for r in refs if not r.edge_id.startswith(":")]
    centre_line = np.concatenate([lanes[i].xy_m for i in lane_chain])
    distances, used = [], []
    with SumoSimulation(womd_net) as sim:
        sim.add_vehicle("ego", route, depart_lane=refs[0].lane_index, depart_pos_m=10.0,
                        depart_speed_mps=speed_mps, keep_lane=True)
        for _ in range(400):
            sim.step()
            states = sim.vehicle_states()
            if "ego" not in states["ids"]:
                if distances:
                    break
                continue
            sim.set_speed("ego", speed_mps)
            k = list(states["ids"]).index("ego")
            np.testing.assert_allclose(np.hypot(*states["vel_mps"][k]), states["speed_mps"][k], atol=1e-9)
            distances.append(geometry.project(states["xy_m"][k:k + 1], centre_line)[0][0])
            used.append(states["lane_ids"][k])
        assert sim.time_s > 0
    assert len(distances) > 50
    assert [r.lane_id for r in refs] == list(dict.fromkeys(used))  # approach, junction, exit: in order
    return np.array(distances), used


def test_vehicle_follows_a_through_movement(womd_net, womd_scenario):
    d, _ = _drive(womd_net, womd_scenario, [207, 395, 487])  # west approach, through the light, east exit
    assert np.median(d) <= 0.5
    assert d.max() <= 1.5


def test_vehicle_follows_a_right_turn(womd_net, womd_scenario):
    d, _ = _drive(womd_net, womd_scenario, [208, 430, 398])
    assert np.median(d) <= 0.5
    assert d.max() <= 1.5


def test_one_simulation_per_process(womd_net):
    from sim.sumo import SumoError, SumoSimulation

    with SumoSimulation(womd_net), pytest.raises(SumoError, match="already running"):
        SumoSimulation(womd_net)
    with SumoSimulation(womd_net) as sim:  # the first one closed cleanly
        sim.step()
        np.testing.assert_allclose(sim.time_s, 0.1)
