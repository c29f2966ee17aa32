"""GraspPointCNN (torch): shapes, parameter count, attention, the normalisation buffer."""

from __future__ import annotations

import torch

from services.trainer.model import (
    GraspPointCNN,
    ScoreModel,
    SpatialAttention,
    Standardise,
    count_parameters,
)
from shared.patch_spec import PATCH_CHANNELS, PATCH_SIZE_PX, PatchSpec

# conv (no bias: BatchNorm shifts) 9*32*9 + 32*64*9 + 64*128*9 = 94,752; BatchNorm 2*(32+64+128)
# = 448; attention 2*49 + 1 = 99; FC 128*128+128 + 128*64+64 + 64+1 = 24,833. Total 120,132: the
# paper's "approximately 285K" does not follow from its own description.
EXPECTED_PARAMS = 94_752 + 448 + 99 + 24_833


def test_logits_and_scores_have_shape_n_by_1() -> None:
    net = GraspPointCNN().eval()
    x = torch.rand(5, len(PATCH_CHANNELS), PATCH_SIZE_PX, PATCH_SIZE_PX)
    with torch.inference_mode():
        logits = net(x)
        scores = ScoreModel(net)(x)
    assert logits.shape == (5, 1)
    assert scores.shape == (5, 1)
    assert torch.all((scores >= 0) & (scores <= 1))
    assert torch.allclose(scores, torch.sigmoid(logits))


def test_feature_maps_are_128_by_4_by_4() -> None:
    net = GraspPointCNN().eval()
    with torch.inference_mode():
        f = net.features(torch.rand(2, 9, 32, 32))
    assert f.shape == (2, 128, 4, 4)


def test_parameter_count_is_what_the_architecture_implies() -> None:
    net = GraspPointCNN()
    assert count_parameters(net) == EXPECTED_PARAMS == 120_132
    # The normaliser and BatchNorm running stats are buffers, never trained.
    assert {n for n, _ in net.named_buffers()} >= {"standardise.mean", "standardise.std"}
    assert all(not n.startswith("standardise") for n, _ in net.named_parameters())


def test_spatial_attention_keeps_shape_and_scales_by_a_map_in_0_1() -> None:
    att = SpatialAttention()
    x = torch.randn(3, 16, 8, 8)
    out = att(x)
    weights = att.attention_map(x)
    assert out.shape == x.shape
    assert weights.shape == (3, 1, 8, 8)
    assert torch.all((weights > 0) & (weights < 1))
    assert torch.allclose(out, x * weights)


def test_standardise_uses_buffers_from_the_spec() -> None:
    spec = PatchSpec(mean=tuple(float(i) for i in range(9)), std=(2.0,) * 9)
    net = GraspPointCNN.for_spec(spec)
    assert net.normalisation() == (spec.mean, spec.std)
    std = Standardise(spec.mean, spec.std)
    x = torch.ones(1, 9, 2, 2) * 4.0
    expected = (4.0 - torch.arange(9.0)) / 2.0
    assert torch.allclose(std(x)[0, :, 0, 0], expected)
    # Travels in the state dict, so a restored model normalises the same way.
    assert "standardise.mean" in net.state_dict()
