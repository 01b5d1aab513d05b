"""Agreement of ``results.metrics`` TTC with SUMO's own SSM device, on a tiny SUMO run.

One libsumo simulation (one per process) on a network built here from plain XML with ``netconvert``:
a straight road with platoons of fast followers behind slow or stopping leaders (car following) and
a priority 4-way crossing with vehicles timed to meet (crossing conflicts). Every vehicle carries the
SSM device (``--device.ssm.probability 1``, TTC with trajectories). Each step the script reads every
vehicle's state from libsumo, converts SUMO front bumper + compass angle to box centre + CCW yaw,
and after the run computes ``ttc_oriented_boxes`` for each (ego, foe, time) sample where SSM gives a
TTC. SSM's trajectory output is stamped one step earlier than the state libsumo reports after
``simulationStep()``; the script checks that from the logged positions and aligns the steps.

Run (about 2 s): ``riskmap bench ssm-agreement [--keep DIR]``
"""

from __future__ import annotations

import argparse
import os
import subprocess
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from networks import frames
from results.metrics import DEFAULT_TTC_CAP_S, ttc_oriented_boxes

STEP_S = 0.1  # [s] SUMO step length
END_S = 170.0  # [s] simulated time
SSM_RANGE_M = 100.0  # [m] SSM detection range
SSM_TTC_THRESHOLD_S = 30.0  # [s] an encounter is logged as a conflict if its TTC drops below this
FOLLOWING_TYPES = {1, 2, 3}  # SSM EncounterType FOLLOWING, FOLLOWING_FOLLOWER, FOLLOWING_LEADER
CROSSING_TYPES = {9, 10, 11, 12, 13}  # CROSSING, _LEADER, _FOLLOWER, EGO/FOE_ENTERED_CONFLICT_AREA
WITHIN_S = 0.1  # [s] agreement tolerance

NODES = """<nodes>
    <node id="C" x="0" y="0" type="priority"/>
    <node id="W" x="-400" y="0"/>
    <node id="E" x="300" y="0"/>
    <node id="S" x="0" y="-400"/>
    <node id="N" x="0" y="300"/>
    <node id="F0" x="-500" y="-1000"/>
    <node id="F1" x="2500" y="-1000"/>
</nodes>
"""
EDGES = """<edges>
    <edge id="WC" from="W" to="C" numLanes="1" speed="20" priority="2"/>
    <edge id="CE" from="C" to="E" numLanes="1" speed="20" priority="2"/>
    <edge id="SC" from="S" to="C" numLanes="1" speed="20" priority="1"/>
    <edge id="CN" from="C" to="N" numLanes="1" speed="20" priority="1"/>
    <edge id="EC" from="E" to="C" numLanes="1" speed="20" priority="2"/>
    <edge id="CW" from="C" to="W" numLanes="1" speed="20" priority="2"/>
    <edge id="FF" from="F0" to="F1" numLanes="1" speed="30"/>
</edges>
"""


@dataclass(frozen=True)
class VehicleState:
    """One vehicle at one step, in the metrics' convention (box centre, CCW yaw from +x)."""

    centre_m: tuple[float, float]
    yaw_rad: float
    vel_mps: tuple[float, float]
    size_m: tuple[float, float]  # (length, width)
    front_m: tuple[float, float]  # SUMO position (front bumper), to check the step alignment


def routes_xml() -> str:
    """Vehicles: car-following platoons and a stopping leader on FF; crossing pairs W->E vs S->N
    (straight) and W->E vs S->W (left turn), timed to meet."""
    lines = ['<routes>',
             '    <vType id="car" length="5" width="1.8" minGap="2.5" sigma="0" tau="1.0" accel="2.6" '
             'decel="4.5" maxSpeed="25" speedFactor="1" speedDev="0"/>',
             '    <vType id="slow" length="4.5" width="1.9" minGap="2.5" sigma="0" tau="1.0" accel="1.5" '
             'decel="4.5" maxSpeed="9" speedFactor="1" speedDev="0"/>',
             # Ignores right of way, so that crossing conflicts happen instead of being yielded away.
             '    <vType id="reckless" length="4.6" width="1.8" minGap="2.5" sigma="0" tau="1.0" accel="2.6" '
             'decel="4.5" maxSpeed="14" speedFactor="1" speedDev="0" jmIgnoreFoeProb="1" '
             'jmIgnoreFoeSpeed="100"/>',
             '    <route id="ff" edges="FF"/>',
             '    <route id="we" edges="WC CE"/>',
             '    <route id="sn" edges="SC CN"/>',
             '    <route id="sw" edges="SC CW"/>']
    vehicles = []
    # Car following: slow leader, then fast followers that catch up and brake (platoon per depart).
    for k, (lead_speed, gap_m) in enumerate([(6.0, 80.0), (8.0, 60.0), (4.0, 120.0)]):
        depart = 25.0 * k
        vehicles.append((depart, f'    <vehicle id="lead{k}" type="slow" route="ff" depart="{depart:.1f}" '
                         f'departPos="{gap_m:.0f}" departSpeed="{lead_speed}"/>'))
        for j in range(2):
            vehicles.append((depart + 2.0 * j, f'    <vehicle id="foll{k}_{j}" type="car" route="ff" '
                             f'depart="{depart + 2.0 * j:.1f}" departPos="0" departSpeed="18"/>'))
    # A leader that stops on the road: its follower closes in on a standing vehicle.
    vehicles.append((90.0, '    <vehicle id="stopper" type="slow" route="ff" depart="90.0" departPos="60" '
                     'departSpeed="8"><stop lane="FF_0" endPos="400" duration="40"/></vehicle>'))
    vehicles.append((92.0, '    <vehicle id="approacher" type="car" route="ff" depart="92.0" departPos="0" '
                     'departSpeed="15"/>'))
    # Crossing: main road W->E at 20 m/s, minor road S->N at 14 m/s ignoring right of way, both
    # 400 m from the junction: the minor vehicle departs ``offset`` s after the main one and would
    # arrive offset + 400 / 14 - 400 / 20 = offset + 8.6 s after it, from -2.4 s to +2.6 s: clear
    # passes, near misses and collisions.
    for k, offset_s in enumerate(np.linspace(-11.0, -6.0, 11)):
        depart = 12.0 * k + 11.0
        vehicles.append((depart, f'    <vehicle id="main{k}" type="car" route="we" depart="{depart:.1f}" '
                         'departSpeed="20"/>'))
        cross_depart = depart + offset_s
        vehicles.append((cross_depart, f'    <vehicle id="minor{k}" type="reckless" route="sn" '
                         f'depart="{cross_depart:.1f}" departSpeed="14"/>'))
    # Left turns S->W across the W->E lane: SSM follows the curved internal lane, our TTC
    # extrapolates the current heading in a straight line.
    for k, offset_s in enumerate(np.linspace(-10.5, -6.5, 9)):
        depart = 12.0 * k + 17.0
        vehicles.append((depart, f'    <vehicle id="through{k}" type="car" route="we" '
                         f'depart="{depart:.1f}" departSpeed="20"/>'))
        vehicles.append((depart + offset_s, f'    <vehicle id="left{k}" type="reckless" route="sw" '
                         f'depart="{depart + offset_s:.1f}" departSpeed="14"/>'))
    lines += [line for _, line in sorted(vehicles, key=lambda item: item[0])]
    lines.append('</routes>')
    return "\n".join(lines) + "\n"


def build_inputs(workdir: Path) -> tuple[Path, Path]:
    """Writes the plain XML network and routes, runs netconvert; returns (net, routes) paths."""
    import sumo

    os.environ.setdefault("SUMO_HOME", sumo.SUMO_HOME)  # silences netconvert's SUMO_HOME warnings
    (workdir / "net.nod.xml").write_text(NODES)
    (workdir / "net.edg.xml").write_text(EDGES)
    net = workdir / "net.net.xml"
    netconvert = os.path.join(sumo.SUMO_HOME, "bin", "netconvert")
    subprocess.run([netconvert, "--node-files", str(workdir / "net.nod.xml"), "--edge-files",
                    str(workdir / "net.edg.xml"), "--no-turnarounds", "true", "-o", str(net)],
                   check=True, capture_output=True, text=True)
    routes = workdir / "routes.rou.xml"
    routes.write_text(routes_xml())
    return net, routes


def run_simulation(net: Path, routes: Path, ssm_file: Path) -> dict[int, dict[str, VehicleState]]:
    """Runs SUMO through libsumo; returns libsumo's states after each ``simulationStep()``, by step."""
    import sumo

    os.environ.setdefault("SUMO_HOME", sumo.SUMO_HOME)
    import libsumo

    from sim.sumo import close_kept

    close_kept()  # a libsumo an earlier episode of this process kept idle (sim.sumo, keep_open) would refuse a start
    libsumo.start([os.path.join(sumo.SUMO_HOME, "bin", "sumo"), "-n", str(net), "-r", str(routes),
                   "--step-length", str(STEP_S), "--end", str(END_S), "--no-step-log", "true",
                   "--no-warnings", "true", "--collision.check-junctions", "true",
                   "--collision.action", "warn",
                   "--device.ssm.probability", "1", "--device.ssm.measures", "TTC",
                   "--device.ssm.thresholds", str(SSM_TTC_THRESHOLD_S), "--device.ssm.range", str(SSM_RANGE_M),
                   "--device.ssm.trajectories", "true", "--device.ssm.file", str(ssm_file),
                   "--precision", "6"])
    states: dict[int, dict[str, VehicleState]] = {}
    try:
        while libsumo.simulation.getMinExpectedNumber() > 0 and libsumo.simulation.getTime() < END_S:
            libsumo.simulationStep()
            step = round(libsumo.simulation.getTime() / STEP_S)
            now: dict[str, VehicleState] = {}
            for vid in libsumo.vehicle.getIDList():
                front = libsumo.vehicle.getPosition(vid)
                angle = libsumo.vehicle.getAngle(vid)
                # The project's one SUMO <-> WOMD conversion (network offset 0: netconvert's own net).
                yaw = float(frames.sumo_angle_deg_to_womd_yaw(angle))
                length, width = libsumo.vehicle.getLength(vid), libsumo.vehicle.getWidth(vid)
                centre = frames.front_bumper_to_centre(np.asarray(front), yaw, length)
                velocity = frames.sumo_velocity_to_womd(libsumo.vehicle.getSpeed(vid), angle)
                now[vid] = VehicleState(centre_m=(float(centre[0]), float(centre[1])), yaw_rad=yaw,
                                        vel_mps=(float(velocity[0]), float(velocity[1])),
                                        size_m=(length, width), front_m=(front[0], front[1]))
            states[step] = now
    finally:
        libsumo.close()
    return states


@dataclass(frozen=True)
class SsmSample:
    """One time stamp of one SSM conflict, as written to its trajectory output."""

    ego: str
    foe: str
    step: int  # SSM time stamp / STEP_S
    encounter_type: int
    ttc_s: float  # NaN where SSM says NA
    ego_front_m: tuple[float, float]


def read_ssm(ssm_file: Path) -> list[SsmSample]:
    """Every (ego, foe, time) sample of SSM's trajectory output."""
    samples = []
    for conflict in ET.parse(ssm_file).getroot().iter("conflict"):
        spans = {child.tag: child.get("values", "").split() for child in conflict}
        for stamp, kind, ttc, ego_pos in zip(spans["timeSpan"], spans["typeSpan"], spans["TTCSpan"],
                                             spans["egoPosition"], strict=True):
            x, y = (float(v) for v in ego_pos.split(","))
            samples.append(SsmSample(ego=conflict.get("ego"), foe=conflict.get("foe"),
                                     step=round(float(stamp) / STEP_S), encounter_type=int(kind),
                                     ttc_s=np.nan if ttc == "NA" else float(ttc), ego_front_m=(x, y)))
    return samples


def alignment_error_m(samples: list[SsmSample], states: dict[int, dict[str, VehicleState]],
                      offset: int) -> float:
    """Median distance between SSM's ego position and libsumo's at SSM step + ``offset``."""
    errors = [np.hypot(s.ego_front_m[0] - states[s.step + offset][s.ego].front_m[0],
                       s.ego_front_m[1] - states[s.step + offset][s.ego].front_m[1])
              for s in samples if s.ego in states.get(s.step + offset, {})]
    return float(np.median(errors)) if errors else np.nan


def our_ttc_s(samples: list[SsmSample], states: dict[int, dict[str, VehicleState]],
              offset: int) -> np.ndarray:
    """(N,) TTC from ``ttc_oriented_boxes`` for each sample, with libsumo's state at step + offset."""
    rows = []
    for s in samples:
        now = states.get(s.step + offset, {})
        if s.ego not in now or s.foe not in now:
            rows.append(None)
            continue
        ego, foe = now[s.ego], now[s.foe]
        rows.append((np.subtract(foe.centre_m, ego.centre_m), np.subtract(foe.vel_mps, ego.vel_mps),
                     ego.yaw_rad, foe.yaw_rad, ego.size_m, foe.size_m))
    present = np.array([row is not None for row in rows])
    ttc = np.full(len(rows), np.nan)
    if present.any():
        d0, rel, yaw_a, yaw_b, size_a, size_b = (np.array(col) for col in zip(*(r for r in rows if r),
                                                                                strict=True))
        ttc[present], _ = ttc_oriented_boxes(d0, rel, yaw_a, yaw_b, size_a, size_b)
    return ttc


def agreement(ssm_ttc: np.ndarray, ours: np.ndarray) -> dict[str, float | int]:
    """Agreement statistics of two TTC series over the same samples (NaN = SSM says NA / no state).

    ``within_0.1s`` is over every sample where SSM defines a TTC, both capped at ``DEFAULT_TTC_CAP_S``
    (SSM gives 1e10 s where we give inf for a closing speed of 1e-9 m/s: both mean "never"); the
    differences and the correlation are over the samples where both are below the cap.
    """
    have_state = ~np.isnan(ours)
    defined = np.isfinite(ssm_ttc) & have_state
    capped_diff = np.abs(np.minimum(ours[defined], DEFAULT_TTC_CAP_S)
                         - np.minimum(ssm_ttc[defined], DEFAULT_TTC_CAP_S))
    both = defined & (ssm_ttc < DEFAULT_TTC_CAP_S) & (ours < DEFAULT_TTC_CAP_S)
    diff = ours[both] - ssm_ttc[both]
    varied = diff.size > 2 and ours[both].std() > 0 and ssm_ttc[both].std() > 0
    return {
        "ssm_defined": int(defined.sum()),
        "within_0.1s": float((capped_diff <= WITHIN_S).mean()) if capped_diff.size else np.nan,
        "both_below_cap": int(both.sum()),
        "median_abs_diff_s": float(np.median(np.abs(diff))) if diff.size else np.nan,
        "p90_abs_diff_s": float(np.percentile(np.abs(diff), 90)) if diff.size else np.nan,
        "median_ours_minus_ssm_s": float(np.median(diff)) if diff.size else np.nan,
        "corr": float(np.corrcoef(ours[both], ssm_ttc[both])[0, 1]) if varied else np.nan,
        # Only one of the two predicts a collision within the cap.
        "ssm_only": int((defined & (ssm_ttc < DEFAULT_TTC_CAP_S) & ~(ours < DEFAULT_TTC_CAP_S)).sum()),
        "ours_only": int((have_state & ~(ssm_ttc < DEFAULT_TTC_CAP_S) & (ours < DEFAULT_TTC_CAP_S)).sum()),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--keep", type=Path, default=None, help="write the SUMO files here and keep them")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        workdir = args.keep or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        net, routes = build_inputs(workdir)
        ssm_file = workdir / "ssm.xml"
        states = run_simulation(net, routes, ssm_file)
        samples = read_ssm(ssm_file)
    sim_s = time.perf_counter() - start

    print(f"SUMO run: {len(states)} steps of {STEP_S} s, {len(samples)} SSM samples, {sim_s:.1f} s wall")
    print(f"cap {DEFAULT_TTC_CAP_S:g} s; within_0.1s over SSM-defined samples (capped), diffs and corr over "
          "samples with both below the cap;\nssm_only / ours_only: samples where only one predicts a "
          "collision within the cap")
    print("step alignment (median |SSM ego position - libsumo front bumper| at SSM step + offset):")
    for offset in (-1, 0, 1):
        print(f"  offset {offset:+d}: {alignment_error_m(samples, states, offset):.4f} m")
    ssm_ttc = np.array([s.ttc_s for s in samples])
    kinds = np.array([s.encounter_type for s in samples])
    turning = np.array([s.ego.startswith("left") or s.foe.startswith("left") for s in samples])
    crossing = np.isin(kinds, list(CROSSING_TYPES))
    groups = {"car-following": np.isin(kinds, list(FOLLOWING_TYPES)),
              "crossing": crossing,
              "  straight": crossing & ~turning,
              "  left turn": crossing & turning}
    for offset, label in ((1, "aligned (libsumo state = SSM stamp + 1 step)"), (0, "not aligned")):
        ours = our_ttc_s(samples, states, offset)
        print(f"\nTTC agreement, {label}:")
        for name, mask in groups.items():
            stats = agreement(ssm_ttc[mask], ours[mask])
            print(f"  {name:14s} " + " ".join(
                f"{key}={value:.4g}" if isinstance(value, float) else f"{key}={value}"
                for key, value in stats.items()))
    print(f"\ntotal wall time {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
