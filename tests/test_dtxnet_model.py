"""The DTXNET network: shapes for all six types, gradients to u, and the control-time rollout."""

from __future__ import annotations

import pytest
import torch

from dtxd.dtxnet.model import TYPES, DTXNet, DTXNetConfig

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound


def _inputs(batch: int = 4, horizon: int = 8):
    g = torch.Generator().manual_seed(0)
    return (
        torch.randn(batch, 6, generator=g),
        torch.rand(batch, 3, 64, 64, generator=g),
        torch.randn(batch, horizon, 2, generator=g),
    )


@pytest.mark.parametrize("kind", TYPES)
def test_output_shapes_follow_the_type(kind: str) -> None:
    torch.manual_seed(0)
    model = DTXNet(DTXNetConfig(type=kind)).eval()
    joints, image, u = _inputs()
    with torch.no_grad():
        pred = model(joints, image, u)
    assert pred.o.shape == (4, 8, 1)
    plus, uses_j, uses_i = kind[1] == "+", kind[0] in "13", kind[0] in "23"
    assert (pred.joints is not None) == (plus and uses_j)
    assert (pred.image is not None) == (plus and uses_i)
    if pred.joints is not None:
        assert pred.joints.shape == (4, 8, 6)
    if pred.image is not None:
        assert pred.image.shape == (4, 8, 1, 64, 64)
        assert pred.image.min().item() >= 0.0 and pred.image.max().item() <= 1.0  # Sigmoid


@pytest.mark.parametrize("kind", ["1-", "2-", "3-"])
def test_minus_types_ignore_what_they_do_not_use(kind: str) -> None:
    model = DTXNet(DTXNetConfig(type=kind)).eval()
    joints, image, u = _inputs()
    base = model(joints, image, u).o
    if kind[0] == "1":
        assert torch.equal(base, model(joints, torch.zeros_like(image), u).o)
    if kind[0] == "2":
        assert torch.equal(base, model(torch.zeros_like(joints), image, u).o)
    if kind[0] == "3":
        assert not torch.equal(base, model(joints, torch.zeros_like(image), u).o)
        assert not torch.equal(base, model(torch.zeros_like(joints), image, u).o)


def test_the_encoder_is_the_papers() -> None:
    model = DTXNet(DTXNetConfig(type="3+"))
    convs = [m for m in model.encoder if isinstance(m, torch.nn.Conv2d)]
    assert [(c.in_channels, c.out_channels) for c in convs] == [(3, 4), (4, 8), (8, 16), (16, 32), (32, 64)]
    assert all(c.kernel_size == (3, 3) and c.stride == (2, 2) and c.padding == (1, 1) for c in convs)
    assert model.encoder(torch.zeros(2, 3, 64, 64)).shape == (2, 256)
    assert model.f_init.in_features == 6 + 256 and model.f_init.out_features == 128
    last = list(model.f_robot_image)[-2:]
    assert isinstance(last[0], torch.nn.ConvTranspose2d) and isinstance(last[1], torch.nn.Sigmoid)


@pytest.mark.parametrize("kind", TYPES)
def test_gradients_reach_u(kind: str) -> None:
    model = DTXNet(DTXNetConfig(type=kind)).eval()
    joints, image, u = _inputs()
    u.requires_grad_(True)
    model.rollout(model.init_state(joints, image), u).o.sum().backward()
    assert u.grad is not None and u.grad.abs().sum() > 0
    assert u.grad[:, 0].abs().sum() > 0  # the first command matters too


@pytest.mark.parametrize("kind", ["1+", "3+"])
def test_rollout_without_f_robot_gives_the_full_forwards_o(kind: str) -> None:
    model = DTXNet(DTXNetConfig(type=kind)).eval()
    joints, image, u = _inputs()
    control = model.rollout(model.init_state(joints, image), u)
    assert control.joints is None and control.image is None
    torch.testing.assert_close(control.o, model(joints, image, u).o)


def test_an_unknown_type_is_refused() -> None:
    with pytest.raises(ValueError, match="1-, 2-, 3-, 1\\+, 2\\+, 3\\+"):
        DTXNetConfig(type="4+")


def test_the_fused_unroll_is_f_update_applied_step_by_step() -> None:
    """eq. update, h(i+1) = f_update([h(i); u(i)]) from c(0) = 0, one LSTMCell call per step."""
    model = DTXNet(DTXNetConfig(type="1-"))
    joints, image, u = _inputs()
    u.requires_grad_(True)
    h = model.init_state(joints, image)
    c, steps = torch.zeros_like(h), []
    for i in range(u.shape[1]):
        h, c = model.f_update(model.u_embed(u[:, i]), (h, c))
        steps.append(model.f_task(h))
    by_step = torch.stack(steps, dim=1)
    fused = model.rollout(model.init_state(joints, image), u).o
    torch.testing.assert_close(fused, by_step)
    (g_step,) = torch.autograd.grad(by_step.sum(), u)
    (g_fused,) = torch.autograd.grad(fused.sum(), u)
    torch.testing.assert_close(g_fused, g_step)  # BPTT (eq. opt) sees the same network
