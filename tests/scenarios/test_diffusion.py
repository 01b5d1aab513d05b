"""The diffusion generator: schedule math, bicycle model, guidance, checkpoints, determinism, overfitting."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from results.generation import GenerationStats  # noqa: E402
from scenarios.diffusion import (  # noqa: E402
    DEFAULT_CHECKPOINT,
    ControlDiffusion,
    DDPMSchedule,
    DiffusionConfig,
    DiffusionGenerator,
    GuidanceConfig,
    bicycle_rollout,
    diffusion_loss,
    load_checkpoint,
    save_checkpoint,
    training_examples,
)
from scenarios.drivable import build_drivable_area  # noqa: E402
from scenarios.generators import make_generator  # noqa: E402
from scenarios.hidden import HiddenAgentConfig, sample_initial_states  # noqa: E402
from tests.scenarios.crossroads import crossroads_scenario  # noqa: E402

pytestmark = pytest.mark.torch


@pytest.fixture(autouse=True)
def _one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)

TINY = DiffusionConfig(d_model=16, heads=2, encoder_layers=1, decoder_layers=1, max_agents=4, max_lanes=4,
                       diffusion_steps=8)


@pytest.mark.parametrize("kind", ["cosine", "linear"])
def test_forward_marginal_matches_its_closed_form(kind) -> None:
    schedule = DDPMSchedule.make(20, kind, beta_end=0.2)
    rng = np.random.default_rng(0)
    u0 = np.full((200_000,), 1.5)
    for k in (1, 7, 20):
        # Chain the one-step transitions u_j = sqrt(alpha_j) u_{j-1} + sqrt(beta_j) eps ...
        u = u0.copy()
        for j in range(1, k + 1):
            u = math.sqrt(schedule.alphas[j]) * u + math.sqrt(schedule.betas[j]) * rng.standard_normal(u.shape)
        # ... and compare with q(u_k | u_0) = N(sqrt(abar_k) u_0, 1 - abar_k).
        abar = schedule.alpha_bars[k]
        np.testing.assert_allclose(u.mean(), math.sqrt(abar) * 1.5, atol=0.01)
        np.testing.assert_allclose(u.var(), 1.0 - abar, rtol=0.02, atol=1e-4)
        direct = schedule.q_sample(u0[:5], np.full(5, k), np.zeros(5))
        np.testing.assert_allclose(direct, math.sqrt(abar) * 1.5)


def test_posterior_mean_and_variance_match_bayes() -> None:
    schedule = DDPMSchedule.make(16, "cosine")
    u_k, a_hat = np.array([0.3, -1.2]), np.array([1.0, 0.5])
    for k in (2, 9, 16):
        abar, abar_prev = schedule.alpha_bars[k], schedule.alpha_bars[k - 1]
        alpha, beta = schedule.alphas[k], schedule.betas[k]
        # Bayes: prior u_{k-1} ~ N(sqrt(abar_prev) a, 1 - abar_prev), likelihood u_k ~ N(sqrt(alpha) u_{k-1}, beta).
        precision = 1.0 / (1.0 - abar_prev) + alpha / beta
        mean = (math.sqrt(abar_prev) * a_hat / (1.0 - abar_prev) + math.sqrt(alpha) * u_k / beta) / precision
        np.testing.assert_allclose(schedule.posterior_mean(u_k, a_hat, k), mean, rtol=1e-10)
        np.testing.assert_allclose(schedule.posterior_variance(k), 1.0 / precision, rtol=1e-10)
        # The paper's expression, written out.
        paper = (math.sqrt(alpha) * (1 - abar_prev) / (1 - abar) * u_k
                 + math.sqrt(abar_prev) * beta / (1 - abar) * a_hat)
        np.testing.assert_allclose(schedule.posterior_mean(u_k, a_hat, k), paper, rtol=1e-12)
    assert schedule.alpha_bars[0] == 1.0 and schedule.alpha_bars[-1] < 1e-3


def test_constant_yaw_rate_draws_a_circle_of_radius_v_over_omega() -> None:
    v, omega = 8.0, 0.4
    initial = torch.tensor([[3.0, -2.0, 0.7, v]], dtype=torch.float64)
    controls = torch.tensor([[[0.0, omega]] * 80], dtype=torch.float64)
    states = bicycle_rollout(initial, controls, 0.1)[0].numpy()  # (81, 4)
    radius = v / omega
    centre = np.array([3.0 - radius * math.sin(0.7), -2.0 + radius * math.cos(0.7)])
    np.testing.assert_allclose(np.hypot(*(states[:, :2] - centre).T), radius, rtol=1e-9)
    np.testing.assert_allclose(states[:, 2], 0.7 + omega * 0.1 * np.arange(81), atol=1e-12)
    np.testing.assert_allclose(states[:, 3], v)
    braking = bicycle_rollout(initial, torch.tensor([[[-4.0, 0.0]] * 30], dtype=torch.float64), 0.1)[0].numpy()
    assert braking[-1, 3] == 0.0 and np.all(np.diff(braking[:, 3]) <= 0)  # stops, never reverses
    np.testing.assert_allclose(np.hypot(*(braking[-1, :2] - braking[0, :2])), v**2 / 8.0, rtol=1e-9)


def test_a_tiny_model_overfits_a_tiny_set() -> None:
    torch.manual_seed(0)
    examples = training_examples([crossroads_scenario()], TINY)
    assert examples.scene.size == 2  # the ego and the crossing car
    ctx = {k: v.repeat(4, *([1] * (v.ndim - 1))) for k, v in examples.context.tensors().items()}
    u0 = torch.as_tensor(examples.controls).repeat(4, 1, 1)
    u0 = u0 + 0.5 * torch.sin(torch.arange(80.0) / 7.0)[None, :, None]  # something to learn beyond zeros
    model = ControlDiffusion(TINY)
    schedule = DDPMSchedule.make(TINY.diffusion_steps, TINY.schedule)

    def loss() -> float:
        with torch.no_grad():
            return float(diffusion_loss(model, schedule, ctx, u0, torch.Generator().manual_seed(5)))

    before = loss()
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    generator = torch.Generator().manual_seed(1)
    for _ in range(150):
        value = diffusion_loss(model, schedule, ctx, u0, generator)
        optimiser.zero_grad()
        value.backward()
        optimiser.step()
    assert loss() < 0.2 * before


def test_checkpoint_round_trip_and_a_mismatched_config_fails(tmp_path) -> None:
    torch.manual_seed(0)
    model = ControlDiffusion(TINY)
    path = save_checkpoint(tmp_path / "tiny.pt", model, {"seed": 0, "data_hash": "x"})
    loaded, provenance = load_checkpoint(path)
    assert loaded.config == TINY and provenance == {"seed": 0, "data_hash": "x"}
    for name, value in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[name], value)
    data = torch.load(path, weights_only=False)
    data["config"]["extra_layers"] = 3
    torch.save(data, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=r"does not match this code: unknown fields \['extra_layers'\]"):
        load_checkpoint(tmp_path / "bad.pt")
    data["config"].pop("extra_layers")
    data["config"]["d_model"] = 32
    torch.save(data, tmp_path / "bad2.pt")
    with pytest.raises(ValueError, match="weights do not fit"):
        load_checkpoint(tmp_path / "bad2.pt")


def _states(scenario, n=6, seed=4):
    return sample_initial_states(scenario, 0, 0, HiddenAgentConfig(num_agents=n), np.random.default_rng(seed))


def test_generation_is_seeded_and_shaped() -> None:
    torch.manual_seed(0)
    generator = DiffusionGenerator(model=ControlDiffusion(TINY))
    scenario = crossroads_scenario(with_hidden_car=False)
    states = _states(scenario, n=3)
    a = generator.generate(scenario, 0, states, 5, np.random.default_rng(11))
    b = generator.generate(scenario, 0, states, 5, np.random.default_rng(11))
    c = generator.generate(scenario, 0, states, 5, np.random.default_rng(12))
    assert len(a) == 3 and a[0].xy_m.shape == (5, 81, 2) and a[0].source == "diffusion"
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.xy_m, y.xy_m)
    assert not np.allclose(a[0].xy_m, c[0].xy_m)
    np.testing.assert_allclose(a[0].xy_m[:, 0], np.tile(states[0].xy_m, (5, 1)))  # they start where sampled
    np.testing.assert_allclose(a[0].weights.sum(), 1.0)
    logged = generator.logged_futures(scenario, 0, [0], 10, 3, np.random.default_rng(0))
    assert len(logged) == 1 and logged[0].xy_m.shape == (3, 81, 2) and logged[0].agent_id == 1


@pytest.fixture(scope="module")
def shipped():
    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip("no shipped diffusion checkpoint")
    return load_checkpoint()[0]


def _stats(scenario, agents):
    stats = GenerationStats()
    stats.add_scene(scenario, 0, agents, build_drivable_area(scenario.road_map), add_to_logged=True)
    return stats.summary()


def _closest_approach_m(scenario, agents) -> float:
    ego = scenario.tracks.xy_m[0, :81]
    return float(np.mean([np.hypot(*(a.xy_m - ego[None]).transpose(2, 0, 1)).min(axis=1).mean() for a in agents]))


def test_guidance_lowers_the_closest_approach_and_keeps_agents_on_the_road(shipped) -> None:
    scenario = crossroads_scenario(with_hidden_car=False)
    states = _states(scenario, n=4)
    plain = DiffusionGenerator(model=shipped, guidance=GuidanceConfig(step_size=0.0))
    guided = DiffusionGenerator(model=shipped)
    free = plain.generate(scenario, 0, states, 3, np.random.default_rng(3))
    pulled = guided.generate(scenario, 0, states, 3, np.random.default_rng(3))
    assert _closest_approach_m(scenario, pulled) < _closest_approach_m(scenario, free) - 0.5
    assert _stats(scenario, pulled)["onroad_rate_pct"] >= _stats(scenario, free)["onroad_rate_pct"] - 1e-9
    assert _stats(scenario, pulled)["ttc_s"] < _stats(scenario, free)["ttc_s"]
    # The road term alone keeps them on the road without the pull toward the ego.
    road = DiffusionGenerator(model=shipped, guidance=dataclasses.replace(GuidanceConfig(), adversarial_weight=0.0))
    kept = road.generate(scenario, 0, states, 3, np.random.default_rng(3))
    assert _stats(scenario, kept)["onroad_rate_pct"] >= _stats(scenario, free)["onroad_rate_pct"]
    assert guided.record()["guidance"]["adversarial_weight"] == 1.0


def test_guidance_through_the_denoiser_and_the_shortcut_both_pull_toward_the_ego(shipped) -> None:
    """The paper's update steps u_k by the gradient of F(D_theta(u_k)) (through the network); the shortcut
    steps a_hat. Both lower the closest approach against unguided samples, from the same noise."""
    scenario = crossroads_scenario(with_hidden_car=False)
    states = _states(scenario, n=4)
    assert GuidanceConfig().through_denoiser
    free = DiffusionGenerator(model=shipped, guidance=GuidanceConfig(step_size=0.0)).generate(
        scenario, 0, states, 3, np.random.default_rng(5))
    paper = DiffusionGenerator(model=shipped).generate(scenario, 0, states, 3, np.random.default_rng(5))
    shortcut = DiffusionGenerator(model=shipped, guidance=GuidanceConfig(through_denoiser=False)).generate(
        scenario, 0, states, 3, np.random.default_rng(5))
    for guided in (paper, shortcut):
        assert _closest_approach_m(scenario, guided) < _closest_approach_m(scenario, free) - 0.5
    # Two different updates: the futures differ.
    assert not np.allclose(paper[0].xy_m, shortcut[0].xy_m)


@pytest.mark.sumo
def test_guided_samples_stay_on_the_road_more_than_the_rule_baseline(shipped, builtin_corpus) -> None:
    from scenarios.generated_scenes import generate_hidden
    from scenarios.womd import iter_scenarios

    # Corpus scenes have curved junction lanes, where the rule baseline leaves the road.
    scenes = [s for _, s in zip(range(6), iter_scenarios(builtin_corpus), strict=False)]
    guided, rule = GenerationStats(), GenerationStats()
    diffusion = DiffusionGenerator(model=shipped)
    for scenario in scenes:
        drivable = build_drivable_area(scenario.road_map)
        for stats, generator in ((guided, diffusion), (rule, make_generator("rule"))):
            hidden = generate_hidden(scenario, generator, 4, 0)
            stats.add_scene(scenario, hidden.ego_index, hidden.agents, drivable, add_to_logged=True)
    assert guided.summary()["onroad_rate_pct"] > rule.summary()["onroad_rate_pct"]
    assert guided.summary()["ttc_s"] < rule.summary()["ttc_s"]
