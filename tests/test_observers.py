"""Neural observer forms: the paper's parameter counts, shapes and layouts, normalisation."""
import pytest
import torch

from train.config import ModelConfig, profile
from train.observers import build, count_parameters

# (benchmark, nx, states, measurements) as in the datasets
GRIDS = {"rd-exp": (101, 1, 1), "rd-pt": (51, 1, 1), "arz": (101, 2, 3)}


@pytest.mark.parametrize("bench, kind, expected", [
    ("rd-exp", "feedforward", 2_368_033), ("rd-pt", "feedforward", 2_368_033), ("arz", "feedforward", 2_368_290),
    ("rd-exp", "recurrent", 549_633), ("rd-pt", "recurrent", 549_633), ("arz", "recurrent", 550_018),
    ("rd-exp", "lstm", 4_917_101), ("arz", "lstm", 6_634_202),
])
def test_paper_parameter_counts(bench, kind, expected):
    nx, s, m = GRIDS[bench]
    model = build(bench, nx, s, m, profile("paper", kind, bench).model, time_varying=bench == "rd-pt")
    assert count_parameters(model) == expected


def test_paper_lstm_count_for_rd_pt_implies_48_nodes():
    """4,440,048 = 4 (96 * 1000 + 1000^2 + 2 * 1000) + 1000 * 48 + 48: a 48-node state,
    not the 51-node grid of the spec; our rd-pt LSTM sees all 51 nodes."""
    cfg = profile("paper", "lstm", "rd-pt").model
    assert count_parameters(build("rd-pt", 48, 1, 1, cfg, True)) == 4_440_048
    assert count_parameters(build("rd-pt", 51, 1, 1, cfg, True)) == 4 * (102 * 1000 + 1000**2 + 2000) + 51 * 1001


@pytest.mark.parametrize("bench", list(GRIDS))
@pytest.mark.parametrize("kind", ["feedforward", "recurrent", "lstm"])
def test_shapes_and_layout(bench, kind):
    nx, s, m = GRIDS[bench]
    cfg = profile("smoke", kind, bench).model
    model = build(bench, nx, s, m, cfg, time_varying=bench == "rd-pt")
    b, w = 3, 7
    u0 = torch.randn(b, nx, s)
    y = torch.rand(b, w, m) + 0.5
    if kind == "recurrent":
        out = model(u0, y[:, 0], torch.full((b,), 0.1))
        assert out.shape == (b, nx, s)
    else:
        out = model(u0, y)
        assert out.shape == (b, w, nx, s)
    # instances stay independent: changing one instance's input leaves the others unchanged
    u1 = u0.clone()
    u1[0] += 1.0
    again = model(u1, y[:, 0], torch.full((b,), 0.1)) if kind == "recurrent" else model(u1, y)
    assert torch.allclose(again[1:], out[1:], atol=1e-6) and not torch.allclose(again[0], out[0])


def test_time_channel_changes_the_recurrent_output():
    model = build("rd-pt", 51, 1, 1, ModelConfig("recurrent", modes=4, width=8, layers=2), time_varying=True)
    u, y = torch.randn(2, 51, 1), torch.randn(2, 1)
    assert model.uses_time
    assert not torch.allclose(model(u, y, torch.zeros(2)), model(u, y, torch.full((2,), 0.5)))


def test_normalisation_is_part_of_the_state_dict():
    model = build("arz", 101, 2, 3, profile("smoke", "recurrent", "arz").model, False)
    model.norm.fit(torch.rand(4, 5, 101, 2) * 10, torch.rand(4, 5, 3) + 1, torch.rand(4, 5, 1), 240.0, 2.0)
    keys = model.state_dict().keys()
    assert {"norm.u_mean", "norm.u_std", "norm.y_mean", "norm.d_std", "norm.t_scale"} <= set(keys)
    clone = build("arz", 101, 2, 3, profile("smoke", "recurrent", "arz").model, False)
    clone.load_state_dict(model.state_dict())
    u, y = torch.rand(2, 101, 2), torch.rand(2, 3) + 1
    assert torch.equal(clone(u, y), model(u, y))


def test_lstm_teacher_forcing_matches_rollout_on_its_own_predictions():
    model = build("rd-exp", 101, 1, 1, profile("smoke", "lstm", "rd-exp").model, False)
    u0, y = torch.randn(2, 101, 1), torch.randn(2, 5, 1)
    rollout = model(u0, y)
    forced = model(u0, y, teacher=rollout)
    assert torch.allclose(rollout, forced, atol=1e-5)


@pytest.mark.parametrize("nx", [50, 51])
def test_a_homogeneous_step_is_scale_equivariant_over_fifty_decades(nx):
    """G(a u, a y, a U) = a G(u, y, U) from a = 1e-25 (a stabilised loop's late signals, whose
    squares underflow float32) to 1e25, in float32; zero in, zero out."""
    torch.manual_seed(0)
    cfg = ModelConfig(kind="recurrent", modes=8, width=12, layers=2, head=16, homogeneous=True)
    model = build("rd-pt", nx, 1, 2, cfg, True, inputs=1).eval()
    u, y, t = torch.randn(3, nx, 1), torch.randn(3, 2), torch.full((3,), 0.3)
    with torch.no_grad():
        ref = model(u, y, t)
        for a in (1e-25, 1e-12, 1e3, 1e25):
            got = model(a * u, a * y, t)
            assert torch.isfinite(got).all() and float((got / a - ref).abs().max() / ref.abs().max()) < 1e-5, a
        zero = model(torch.zeros(3, nx, 1), torch.zeros(3, 2), t)
    assert torch.isfinite(zero).all() and float(zero.abs().max()) < 1e-25
