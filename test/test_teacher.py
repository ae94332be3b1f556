"""EMA teacher: cosine momentum schedule, the EMA formula, frozen projection, targets of eq. 3, resume."""

from __future__ import annotations

import io

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model.config import ModelConfig
from biview_touch_ros.model.encoder import TactileEncoder
from biview_touch_ros.model.masking import sample_functional_mask
from biview_touch_ros.model.teacher import EMATeacher, ProjectionHead


class TinyLinear(nn.Module):
    """Stand-in 'encoder' for the EMA formula: a Linear(2 -> 1) plus a buffer."""

    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(2, 1)
        self.register_buffer("count", torch.tensor([0.0]))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        return self.lin(x)


class ToyEncoder(nn.Module):
    """(B, T, C) -> (B, P, K, d_e) with an input-independent offset, like a real encoder's embeddings."""

    def __init__(self, T: int = 4, C: int = 3, P: int = 2, K: int = 3, d_e: int = 5) -> None:
        super().__init__()
        self.P, self.K, self.d_e = P, K, d_e
        self.lin = nn.Linear(T * C // P, K * d_e)
        self.offset = nn.Parameter(torch.randn(P, K, d_e))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        B = x.shape[0]
        h = torch.tanh(self.lin(x.reshape(B, self.P, -1)))
        return h.reshape(B, self.P, self.K, self.d_e) + self.offset


def _set_linear(mod: TinyLinear, w: list[float], b: float) -> None:
    with torch.no_grad():
        mod.lin.weight.copy_(torch.tensor([w]))
        mod.lin.bias.copy_(torch.tensor([b]))


@pytest.fixture(scope="module")
def tiny_encoder() -> TactileEncoder:
    torch.manual_seed(0)
    return TactileEncoder(ModelConfig.load("tiny"), HandLayout.default())


# ----------------------------------------------------------------------------- schedule
def test_cosine_schedule_endpoints_and_midpoint() -> None:
    t = EMATeacher(TinyLinear(), 2, 1, total_steps=100)
    assert t.momentum(0) == pytest.approx(0.996, abs=1e-12)
    assert t.momentum(100) == pytest.approx(1.0, abs=1e-12)
    assert t.momentum(50) == pytest.approx(0.998, abs=1e-12)
    # m(25) = 1 - 0.004 * (cos(pi/4) + 1) / 2 = 1 - 0.002 * 1.70710678
    assert t.momentum(25) == pytest.approx(1.0 - 0.002 * 1.7071067811865475, abs=1e-12)
    # clamped outside [0, total_steps], monotone inside
    assert t.momentum(-5) == t.momentum(0) and t.momentum(1000) == t.momentum(100)
    ms = [t.momentum(s) for s in range(101)]
    assert all(a <= b for a, b in zip(ms, ms[1:], strict=False))


def test_schedule_arguments_are_validated() -> None:
    with pytest.raises(ValueError, match="total_steps"):
        EMATeacher(TinyLinear(), 2, 1, total_steps=0)
    with pytest.raises(ValueError, match="momentum_start <= momentum_end"):
        EMATeacher(TinyLinear(), 2, 1, momentum_start=0.999, momentum_end=0.99, total_steps=10)


# ----------------------------------------------------------------------------- EMA update
def test_ema_update_equals_the_formula_by_hand() -> None:
    student = TinyLinear()
    _set_linear(student, [1.0, 2.0], 3.0)
    teacher = EMATeacher(student, 2, 1, total_steps=10)
    # the student moves on; the teacher still holds the copy
    _set_linear(student, [3.0, -2.0], 0.0)
    student.count.fill_(7.0)
    m = teacher.update(student, step=0)  # m = 0.996
    assert m == pytest.approx(0.996)
    # 0.996 * [1, 2] + 0.004 * [3, -2] = [0.996 + 0.012, 1.992 - 0.008] = [1.008, 1.984];  0.996 * 3 + 0.004 * 0 = 2.988
    assert torch.allclose(teacher.encoder.lin.weight, torch.tensor([[1.008, 1.984]]), atol=1e-6)
    assert torch.allclose(teacher.encoder.lin.bias, torch.tensor([2.988]), atol=1e-6)
    assert float(teacher.encoder.count) == 7.0  # buffers are copied, not averaged
    m = teacher.update(student, step=5)  # m = 0.998
    assert m == pytest.approx(0.998)
    # 0.998 * [1.008, 1.984] + 0.002 * [3, -2] = [1.005984 + 0.006, 1.980032 - 0.004] = [1.011984, 1.976032]
    # 0.998 * 2.988 + 0.002 * 0 = 2.982024
    assert torch.allclose(teacher.encoder.lin.weight, torch.tensor([[1.011984, 1.976032]]), atol=1e-6)
    assert torch.allclose(teacher.encoder.lin.bias, torch.tensor([2.982024]), atol=1e-6)
    assert teacher.last_step == 5
    # at the end of the schedule m = 1: the teacher no longer moves
    before = teacher.encoder.lin.weight.clone()
    assert teacher.update(student, step=10) == pytest.approx(1.0)
    assert torch.equal(teacher.encoder.lin.weight, before)


def test_update_rejects_a_different_architecture() -> None:
    teacher = EMATeacher(TinyLinear(), 2, 1, total_steps=10)
    with pytest.raises(ValueError, match="do not match"):
        teacher.update(ToyEncoder(), step=1)
    other = TinyLinear()
    other.lin = nn.Linear(3, 1)
    with pytest.raises(ValueError, match="shape"):
        teacher.update(other, step=1)


# ----------------------------------------------------------------------------- frozen / no grads
def test_teacher_has_no_grads_and_stays_in_eval(tiny_encoder: TactileEncoder) -> None:
    student = tiny_encoder
    teacher = EMATeacher(student, 16, 16, total_steps=10)
    assert all(not p.requires_grad for p in teacher.parameters())
    assert all(p.requires_grad for p in student.parameters())  # the student is untouched
    assert teacher.encoder is not student
    teacher.train()
    assert not teacher.training and not teacher.encoder.training and not teacher.projection.training
    x = torch.randn(2, 60, 290, requires_grad=True)
    z = teacher.targets(x)
    assert not z.requires_grad and z.grad_fn is None


def test_projection_head_is_frozen_and_seeded() -> None:
    a, b, c = ProjectionHead(8, 4, seed=3), ProjectionHead(8, 4, seed=3), ProjectionHead(8, 4, seed=4)
    assert all(not p.requires_grad for p in a.parameters())
    assert torch.equal(a.linear.weight, b.linear.weight) and torch.equal(a.linear.bias, b.linear.bias)
    assert not torch.equal(a.linear.weight, c.linear.weight)
    assert float(a.linear.weight.abs().max()) <= 8**-0.5
    u = torch.randn(5, 8)
    expected = F.linear(F.layer_norm(u, (8,)), a.linear.weight, a.linear.bias)
    assert torch.allclose(a(u), expected, atol=1e-6)
    with pytest.raises(ValueError, match="d_e=8"):
        a(torch.randn(5, 7))


# ----------------------------------------------------------------------------- targets (eq. 3)
def _direct_targets(teacher: EMATeacher, x: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        diff = teacher.encoder(x, None) - teacher.encoder(torch.zeros_like(x), None)
        return F.normalize(teacher.projection(diff), dim=-1)


def test_targets_equal_direct_computation_on_a_toy_encoder() -> None:
    torch.manual_seed(1)
    teacher = EMATeacher(ToyEncoder(), 5, 4, total_steps=10)
    x = torch.randn(3, 4, 3)
    z = teacher.targets(x)
    assert z.shape == (3, 2, 3, 4)
    assert torch.allclose(z, _direct_targets(teacher, x), atol=1e-6)
    assert torch.allclose(z.norm(dim=-1), torch.ones(3, 2, 3), atol=1e-5)
    # the input-independent offset cancels: shifting it leaves the targets unchanged
    with torch.no_grad():
        teacher.encoder.offset.add_(5.0)
    assert torch.allclose(teacher.targets(x), z, atol=1e-5)


def test_targets_with_the_real_tiny_encoder(tiny_encoder: TactileEncoder) -> None:
    teacher = EMATeacher(tiny_encoder, 16, 16, total_steps=10)
    torch.manual_seed(2)
    x = torch.randn(3, 60, 290)
    z = teacher.targets(x)
    P = tiny_encoder.num_patches
    assert z.shape == (3, P, 11, 16)
    assert torch.allclose(z.norm(dim=-1), torch.ones(3, P, 11), atol=1e-5)
    assert torch.allclose(z, _direct_targets(teacher, x), atol=1e-5)
    # per-window: the batch does not leak between windows (E(0) is broadcast correctly)
    assert torch.allclose(teacher.targets(x[1:2]), z[1:2], atol=1e-5)
    # a zero window: E(0) - E(0) = 0, LayerNorm(0) = 0, so every token is the projection bias direction
    z0 = teacher.targets(torch.zeros(1, 60, 290))
    bias_dir = F.normalize(teacher.projection.linear.bias, dim=0)
    assert torch.allclose(z0, bias_dir.expand_as(z0), atol=1e-5)


def test_targets_follow_the_ema_weights_not_the_student(tiny_encoder: TactileEncoder) -> None:
    student = TactileEncoder(ModelConfig.load("tiny"), HandLayout.default())
    student.load_state_dict(tiny_encoder.state_dict())
    teacher = EMATeacher(student, 16, 16, momentum_start=0.5, momentum_end=0.5, total_steps=10)
    x = torch.randn(2, 60, 290)
    z_before = teacher.targets(x)
    with torch.no_grad():
        for p in student.parameters():
            p.add_(0.05 * torch.randn_like(p))
    assert torch.allclose(teacher.targets(x), z_before)  # no update yet: unchanged
    teacher.update(student, step=1)
    z_after = teacher.targets(x)
    assert not torch.allclose(z_after, z_before, atol=1e-4)
    assert torch.allclose(z_after, _direct_targets(teacher, x), atol=1e-5)


def test_student_trains_against_teacher_targets(tiny_encoder: TactileEncoder) -> None:
    """Gradients reach the student through a masked forward, never the teacher."""
    student = TactileEncoder(ModelConfig.load("tiny"), HandLayout.default())
    student.load_state_dict(tiny_encoder.state_dict())
    teacher = EMATeacher(student, 16, 16, total_steps=10)
    x = torch.randn(2, 60, 290)
    fm = sample_functional_mask(HandLayout.default(), 2, student.num_patches, torch.Generator().manual_seed(0))
    z_t = teacher.targets(x)
    z_hat = F.normalize(teacher.projection(student(x, fm.masked)), dim=-1)
    loss = ((2 - 2 * (z_hat * z_t).sum(-1)) * fm.primary).sum() / fm.primary.sum()
    loss.backward()
    assert all(p.grad is None for p in teacher.parameters())
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in student.parameters())


# ----------------------------------------------------------------------------- resume
def test_state_dict_round_trip_resumes_exactly(tiny_encoder: TactileEncoder) -> None:
    student = TactileEncoder(ModelConfig.load("tiny"), HandLayout.default())
    student.load_state_dict(tiny_encoder.state_dict())
    a = EMATeacher(student, 16, 16, total_steps=20, projection_seed=5)
    for step in range(3):
        with torch.no_grad():
            for p in student.parameters():
                p.add_(0.01 * torch.randn_like(p))
        a.update(student, step)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    fresh = TactileEncoder(ModelConfig.load("tiny"), HandLayout.default())
    b = EMATeacher(fresh, 16, 16, total_steps=20, projection_seed=0)  # different init, overwritten by load
    b.load_state_dict(state)
    assert b.last_step == 2
    for (na, pa), (nb, pb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert na == nb
        if isinstance(pa, torch.Tensor):
            assert torch.equal(pa, pb), na
    a.update(student, 3)
    b.update(student, 3)
    x = torch.randn(2, 60, 290)
    assert torch.equal(a.targets(x), b.targets(x))
    c = EMATeacher(fresh, 16, 16, total_steps=30)
    with pytest.raises(ValueError, match="total_steps=20"):
        c.load_state_dict(state)
