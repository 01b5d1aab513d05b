"""Hidden-agent generators behind one registry: Log-Replay, the rule-based baseline, and (from its own
torch module) the guided diffusion generator.

Paper, Table II compares three sources of occluded agents: the logged ones ("Log-Replay"), constant
velocity from sampled initial states ("Rule-based") and the guided diffusion model ("Ours"). Each is a
``Generator`` whose ``generate`` returns ``scenarios.hidden.HiddenAgent`` s over the horizon from the
initial states' step:

* ``log``: the scene's logged occluded agents (the interactions stored with the scene, or found by
  ``scenarios.selection.occluded_interactions``), one future each (S = 1, the log); initial states are
  ignored.
* ``rule``: each initial state keeps its speed along its heading (x_t = x_0 + v t (cos psi, sin psi));
  deterministic, so one future (S = 1) whatever ``num_samples`` asks.
* ``diffusion``: registered by ``scenarios.diffusion`` (torch), imported on first use.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence

import numpy as np

from scenarios.hidden import HiddenAgent, InitialState, first_visible_steps, fresh_agent_ids
from scenarios.model import Scenario
from scenarios.registry import Registry
from scenarios.selection import occluded_interactions, stored_choice
from scenarios.visibility import FovConfig

DEFAULT_HORIZON_S = 8.0  # [s] the paper's horizon (first 8 s of each scene)

LAZY_GENERATORS = {"diffusion": "scenarios.diffusion"}
"""Generators registered by a module that needs a heavy dependency, imported when first asked for."""


class Generator(abc.ABC):
    """Makes hidden agents for a scene from the ego's point of view.

    Attributes:
        name: registry key.
        horizon_s: [s] span of every future.
        fov: the ego's sensor model (for each future's first-visible step).
    """

    name: str = ""

    def __init__(self, horizon_s: float = DEFAULT_HORIZON_S, fov: FovConfig | None = None) -> None:
        if not np.isfinite(horizon_s) or horizon_s <= 0:
            raise ValueError(f"{type(self).__name__}: horizon_s must be finite and > 0, got {horizon_s!r}")
        self.horizon_s = float(horizon_s)
        self.fov = FovConfig() if fov is None else fov

    def times_s(self, scenario: Scenario) -> np.ndarray:
        """(T,) [s] 0, dt, ..., horizon_s at the scene's step length."""
        steps = round(self.horizon_s / scenario.dt_s)
        return scenario.dt_s * np.arange(steps + 1)

    @abc.abstractmethod
    def generate(self, scenario: Scenario, ego_index: int, initial_states: Sequence[InitialState],
                 num_samples: int, rng: np.random.Generator) -> tuple[HiddenAgent, ...]:
        """Hidden agents (S futures each, S <= ``num_samples``) from ``initial_states``."""


GENERATORS: Registry[Callable[..., Generator]] = Registry("generator", lazy=LAZY_GENERATORS)
"""Registry: name -> factory taking keyword options."""


def register_generator(name: str, factory: Callable[..., Generator] | None = None):  # type: ignore[no-untyped-def]
    """Register ``factory`` under ``name`` (usable as a class decorator); refuses a name twice."""
    register = GENERATORS.decorator(name)
    return register(factory) if factory is not None else register


def known_generators() -> list[str]:
    """Names ``make_generator`` accepts, including the lazily imported ones."""
    return GENERATORS.known()


def make_generator(name: str, **options: object) -> Generator:
    """The generator registered as ``name``; unknown names raise ``ValueError`` listing the known ones."""
    return GENERATORS.lookup(name)(**options)


def make_hidden_generator(name: str, fov: FovConfig, checkpoint: str = "", horizon_s: float | None = None
                          ) -> Generator:
    """The generator a hidden-agent config names (``scenarios.hidden.HiddenAgentConfig.generator`` and
    ``.checkpoint``: "" is the generator's own) for the sensor ``fov``, its futures ``horizon_s`` long (None: the
    generator's default). Episodes, the training labels and a run's preflight all build it here."""
    options: dict[str, object] = {"fov": fov}
    if checkpoint:
        options["checkpoint"] = checkpoint
    if horizon_s is not None:
        options["horizon_s"] = horizon_s
    return make_generator(name, **options)


def _check_request(scenario: Scenario, ego_index: int, num_samples: int) -> None:
    if not 0 <= ego_index < scenario.tracks.num_agents:
        raise ValueError(f"scenario {scenario.scenario_id!r}: ego_index {ego_index} outside the "
                         f"{scenario.tracks.num_agents} tracks")
    if isinstance(num_samples, bool) or not isinstance(num_samples, int | np.integer) or num_samples < 1:
        raise ValueError(f"num_samples must be an int >= 1, got {num_samples!r}")


@register_generator("log")
class LogGenerator(Generator):
    """The scene's logged occluded agents (Log-Replay). ``start_step`` is the window's first step."""

    name = "log"

    def __init__(self, horizon_s: float = DEFAULT_HORIZON_S, fov: FovConfig | None = None,
                 start_step: int | None = None) -> None:
        super().__init__(horizon_s, fov)
        self.start_step = start_step

    def hidden_track_indices(self, scenario: Scenario, ego_index: int) -> list[int]:
        """Track indices of the logged occluded agents of ``ego_index``: the stored choice where it is
        this ego's, else ``occluded_interactions``."""
        choice = stored_choice(scenario)
        if choice is not None and choice.ego_index == ego_index:
            interactions = choice.interactions
        else:
            interactions = tuple(occluded_interactions(scenario, ego_index))
        return sorted({i.other_index for i in interactions})

    def generate(self, scenario: Scenario, ego_index: int, initial_states: Sequence[InitialState],
                 num_samples: int, rng: np.random.Generator) -> tuple[HiddenAgent, ...]:
        _check_request(scenario, ego_index, num_samples)
        tracks = scenario.tracks
        if self.start_step is not None:
            start = self.start_step
        elif initial_states:
            start = initial_states[0].step
        else:
            start = 0
        t = self.times_s(scenario)
        steps = np.arange(start, start + t.size)
        inside = steps < tracks.num_steps
        take = np.minimum(steps, tracks.num_steps - 1)
        agents = []
        for a in self.hidden_track_indices(scenario, ego_index):
            valid = tracks.valid[a, take] & inside  # (T,)
            if not valid.any():
                continue
            size = tracks.box_size_m(int(take[int(np.argmax(valid))]))[a]
            xy = np.where(valid[:, None], tracks.xy_m[a, take], 0.0)[None]  # (1, T, 2)
            yaw = np.where(valid, tracks.yaw_rad[a, take], 0.0)[None]
            vel = np.where(valid[:, None], tracks.vel_mps[a, take], 0.0)[None]
            first = first_visible_steps(scenario, ego_index, start, xy, yaw, float(size[0]), float(size[1]),
                                        valid[None], self.fov, exclude=(a,))
            agents.append(HiddenAgent(agent_id=int(tracks.ids[a]), initial=None, t_s=t, xy_m=xy, yaw_rad=yaw,
                                      vel_mps=vel, weights=np.ones(1), source="log", first_visible_step=first,
                                      start_step=int(start), length_m=max(float(size[0]), 0.1),
                                      width_m=max(float(size[1]), 0.1), valid=valid[None]))
        return tuple(agents)


def constant_velocity_rollout(initial: InitialState, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rule-based future: ``x_t = x_0 + v t (cos psi, sin psi)``, heading and velocity kept.

    Returns:
        (T, 2) [m] positions, (T,) [rad] headings, (T, 2) [m/s] velocities.
    """
    direction = np.array([np.cos(initial.yaw_rad), np.sin(initial.yaw_rad)])  # (2,)
    xy = initial.xy_m[None, :] + initial.speed_mps * t_s[:, None] * direction[None, :]  # (T, 2)
    yaw = np.full(t_s.shape, initial.yaw_rad)
    vel = np.broadcast_to(initial.speed_mps * direction, (t_s.size, 2)).copy()
    return xy, yaw, vel


@register_generator("rule")
class RuleGenerator(Generator):
    """Constant velocity along the heading from each sampled initial state (the paper's rule-based baseline)."""

    name = "rule"

    def generate(self, scenario: Scenario, ego_index: int, initial_states: Sequence[InitialState],
                 num_samples: int, rng: np.random.Generator) -> tuple[HiddenAgent, ...]:
        _check_request(scenario, ego_index, num_samples)
        t = self.times_s(scenario)
        ids = fresh_agent_ids(scenario, len(initial_states))
        agents = []
        for agent_id, initial in zip(ids, initial_states, strict=True):
            xy, yaw, vel = constant_velocity_rollout(initial, t)
            first = first_visible_steps(scenario, ego_index, initial.step, xy[None], yaw[None], initial.length_m,
                                        initial.width_m, fov=self.fov)
            agents.append(HiddenAgent(agent_id=int(agent_id), initial=initial, t_s=t, xy_m=xy[None],
                                      yaw_rad=yaw[None], vel_mps=vel[None], weights=np.ones(1), source="rule",
                                      first_visible_step=first, start_step=initial.step,
                                      length_m=initial.length_m, width_m=initial.width_m))
        return tuple(agents)
