"""The LTTD fusion computes exactly the paper's equations (float64, small dimensions)."""

import itertools

import pytest
import torch

from ltfed.errors import ConfigError
from ltfed.models.lttd import (
    LTTDConfig,
    LTTDFusion,
    contraction_order,
    decomposed_logits,
    full_interaction_parameters,
    joint_representation,
    attend_empty_history,
    masked_triplet_softmax,
    reconstruct_interaction,
)

HISTORY = 3
FRAME_DIM, TOKEN_DIM, N_TOKENS = 5, 7, 4


def make_fusion(inputs="all", glimpses=2, seed=0, affine_joint=True):
    torch.manual_seed(seed)
    # the paper's layout: one element per previous step in M1 and M2 (the equations are the same for vectors)
    config = LTTDConfig(inputs=inputs, hidden_dim=8, slices=4, glimpses=glimpses, joint_dim=6, dropout=0.0,
                        affine_joint=affine_joint, steering_tokens="per_step", frame_tokens="per_step")
    return LTTDFusion(config, frame_dim=FRAME_DIM, token_dim=TOKEN_DIM, history_len=HISTORY).double().eval()


def make_inputs(batch=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    frames = torch.randn(batch, HISTORY, FRAME_DIM, generator=g, dtype=torch.float64)
    steering = torch.randn(batch, HISTORY, generator=g, dtype=torch.float64)
    tokens = torch.randn(batch, N_TOKENS, TOKEN_DIM, generator=g, dtype=torch.float64)
    mask = torch.ones(batch, HISTORY, dtype=torch.bool)
    return frames, steering, tokens, mask


def projection_factors(fusion, modality, glimpse):
    """W_l of one glimpse as (h, R, p), from the Linear weight (g*R*p, h)."""
    cfg = fusion.config
    weight = fusion.attention_proj[modality].weight.T  # (h, g*R*p)
    return weight.reshape(cfg.hidden_dim, cfg.glimpses, cfg.slices, -1)[:, glimpse]


def test_decomposed_logits_equal_contraction_with_reconstructed_tensor():
    fusion = make_fusion()
    frames, steering, tokens, _ = make_inputs()
    embedded = fusion.embed_modalities(frames, steering, tokens)
    E1, E2, E3 = (embedded[m] for m in ("frames", "steering", "image"))
    glimpses = range(fusion.config.glimpses)
    W_all = [[projection_factors(fusion, m, glimpse) for m in ("frames", "steering", "image")] for glimpse in glimpses]
    factors = [torch.stack([torch.einsum("bnh,hrp->bnrp", E, W_all[glimpse][l]) for glimpse in glimpses], dim=1)
               for l, E in enumerate((E1, E2, E3))]  # (batch, glimpses, n_l, R, p)
    all_glimpses = decomposed_logits(factors, fusion.cores)
    assert all_glimpses.shape == (2, fusion.config.glimpses, HISTORY, HISTORY, N_TOKENS)
    for glimpse in glimpses:
        W = W_all[glimpse]
        decomposed = all_glimpses[:, glimpse]
        T_M = reconstruct_interaction(fusion.cores[glimpse], W)  # (h, h, h)
        assert T_M.shape == (8, 8, 8)
        explicit = torch.zeros_like(decomposed)
        for b, i, j, k in itertools.product(range(2), range(HISTORY), range(HISTORY), range(N_TOKENS)):
            explicit[b, i, j, k] = torch.einsum("abc,a,b,c->", T_M, E1[b, i], E2[b, j], E3[b, k])
        torch.testing.assert_close(decomposed, explicit, rtol=1e-10, atol=1e-12)


def test_the_modalities_are_contracted_fewest_tokens_first_and_give_the_explicit_logits():
    assert contraction_order([5, 1, 1]) == [1, 2, 0]  # the default layouts: image and steering first
    assert contraction_order([3, 7]) == [0, 1] and contraction_order([4, 4, 2]) == [2, 0, 1]  # ties: in order
    generator = torch.Generator().manual_seed(0)
    counts, ranks = (5, 1, 3), (2, 3, 4)
    factors = [torch.randn(4, 2, n, 6, p, generator=generator, dtype=torch.float64) for n, p in zip(counts, ranks)]
    cores = torch.randn(2, 6, *ranks, generator=generator, dtype=torch.float64)
    fast = decomposed_logits(factors, cores)
    assert fast.shape == (4, 2, *counts)
    explicit = torch.einsum("bgirx,bgjry,bgkrz,grxyz->bgijk", *factors, cores)
    torch.testing.assert_close(fast, explicit, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("affine_joint", [False, True])
def test_joint_representation_equals_triple_sum_with_rank_one_T_sc(affine_joint):
    """eq:transformed_hypo; an affine W_z is the same form over modalities augmented with a constant 1."""
    fusion = make_fusion(glimpses=1, affine_joint=affine_joint)
    frames, steering, tokens, mask = make_inputs()
    z = fusion(frames, steering, tokens, mask)

    embedded = fusion.embed_modalities(frames, steering, tokens)
    attention = fusion.attention(embedded, mask)[:, 0]  # (batch, n1, n2, n3)
    names = ("frames", "steering", "image")
    Wz = [fusion.joint_proj[m].weight.T for m in names]  # (h, d_z)
    E1, E2, E3 = (embedded[m] for m in names)
    if affine_joint:  # [e, 1] @ [[W], [b]]
        Wz = [torch.cat([w, fusion.joint_proj[m].bias[None]]) for w, m in zip(Wz, names)]
        E1, E2, E3 = (torch.cat([E, torch.ones(*E.shape[:-1], 1, dtype=E.dtype)], -1) for E in (E1, E2, E3))
    # eq:transformed_hypo with T_sc[a, b, c, d] = Wz1[a, d] Wz2[b, d] Wz3[c, d] (rank-1 G_sc)
    T_sc = torch.einsum("ad,bd,cd->abcd", *Wz)
    explicit = torch.zeros_like(z)
    for b in range(z.shape[0]):
        for i, j, k in itertools.product(range(HISTORY), range(HISTORY), range(N_TOKENS)):
            z_p = torch.einsum("abcd,a,b,c->d", T_sc, E1[b, i], E2[b, j], E3[b, k])
            explicit[b] += attention[b, i, j, k] * z_p
    torch.testing.assert_close(z, explicit, rtol=1e-10, atol=1e-12)


def test_glimpses_sum_their_joint_representations():
    fusion = make_fusion(glimpses=3)
    frames, steering, tokens, mask = make_inputs()
    embedded = fusion.embed_modalities(frames, steering, tokens)
    maps = fusion.attention(embedded, mask)
    values = [fusion.joint_proj[m](embedded[m]) for m in fusion.modalities]
    expected = sum(joint_representation(maps[:, g], values) for g in range(3))
    torch.testing.assert_close(fusion(frames, steering, tokens, mask), expected)


@pytest.mark.parametrize("inputs, first", [("image+frames", "frames"), ("image+steering", "steering")])
def test_two_modalities_are_bilinear_attention(inputs, first):
    """Proposition 1 (eq:convertFunction): z_k = (E1 Wz1)_k^T M (E3 Wz3)_k; logits are bilinear forms."""
    fusion = make_fusion(inputs=inputs, glimpses=1)
    frames, steering, tokens, mask = make_inputs()
    z = fusion(frames, steering, tokens, mask)

    embedded = fusion.embed_modalities(frames, steering, tokens)
    E1, E3 = embedded[first], embedded["image"]
    # attention logits: Σ_r (E1 W1r) G_r (E3 W3r)^T
    W1 = projection_factors(fusion, first, 0)
    W3 = projection_factors(fusion, "image", 0)
    logits = torch.einsum("bih,hrp,rpq,bkg,grq->bik", E1, W1, fusion.cores[0], E3, W3)
    attention = torch.softmax(logits.flatten(1), dim=1).view_as(logits)
    torch.testing.assert_close(fusion.attention(embedded, mask)[:, 0], attention)
    U = fusion.joint_proj[first](E1)  # (batch, n1, d_z)
    V = fusion.joint_proj["image"](E3)  # (batch, n3, d_z)
    bilinear = torch.einsum("bid,bik,bkd->bd", U, attention, V)
    torch.testing.assert_close(z, bilinear)


def test_masked_history_gets_exactly_zero_attention():
    fusion = make_fusion()
    frames, steering, tokens, mask = make_inputs(batch=3)
    mask[0, :2] = False  # first two slots are padding (start of an episode)
    mask[1, :] = False  # no history at all
    embedded = fusion.embed_modalities(frames, steering, tokens)
    maps = fusion.attention(embedded, attend_empty_history(mask))
    assert torch.all(maps[0, :, :2] == 0) and torch.all(maps[0, :, :, :2] == 0)
    torch.testing.assert_close(maps[0].sum(dim=(1, 2, 3)), torch.ones(2, dtype=torch.float64))
    # no history at all: every weight on the most recent (zeroed) slot, none elsewhere
    assert torch.all(maps[1, :, :-1] == 0) and torch.all(maps[1, :, :, :-1] == 0)
    torch.testing.assert_close(maps[1, :, -1, -1].sum(dim=-1), torch.ones(2, dtype=torch.float64))
    torch.testing.assert_close(maps[2].sum(dim=(1, 2, 3)), torch.ones(2, dtype=torch.float64))
    # padded slots' content cannot change the output
    z = fusion(frames, steering, tokens, mask)
    frames2, steering2 = frames.clone(), steering.clone()
    frames2[0, :2] += 100.0
    steering2[0, :2] -= 7.0
    frames2[1] += 3.0
    steering2[1] += 1.0
    torch.testing.assert_close(fusion(frames2, steering2, tokens, mask)[:2], z[:2])
    assert torch.isfinite(z).all()
    # ... and an episode's first frame (no history) still depends on the image
    tokens2 = tokens.clone()
    tokens2[1] += 1.0
    assert not torch.allclose(fusion(frames, steering, tokens2, mask)[1], z[1])


def test_masked_softmax_matches_softmax_when_nothing_is_masked():
    logits = torch.randn(2, 3, 4, 5, dtype=torch.float64)
    expected = torch.softmax(logits.flatten(1), 1).view_as(logits)
    torch.testing.assert_close(masked_triplet_softmax(logits, [None, None, None]), expected)


def test_masked_softmax_normalises_each_glimpse_separately():
    logits = torch.randn(2, 3, 4, 5, dtype=torch.float64)  # (batch, glimpses, n1, n2)
    mask = torch.tensor([[True, True, False, True], [True, False, False, False]])
    weights = masked_triplet_softmax(logits, [mask, None])
    torch.testing.assert_close(weights.sum(dim=(2, 3)), torch.ones(2, 3, dtype=torch.float64))
    assert (weights[0, :, 2] == 0).all() and (weights[1, :, 1:] == 0).all()
    for glimpse in range(3):  # the same as masking each glimpse on its own
        torch.testing.assert_close(weights[:, glimpse], masked_triplet_softmax(logits[:, glimpse], [mask, None]))


def test_gradients_reach_every_parameter():
    fusion = make_fusion()
    fusion.train()
    frames, steering, tokens, mask = make_inputs(batch=4)
    mask[0, 0] = False
    fusion(frames, steering, tokens, mask).pow(2).sum().backward()
    for name, parameter in fusion.named_parameters():
        assert parameter.grad is not None, name
        assert parameter.grad.abs().sum() > 0, name


def test_never_builds_the_full_triplet_tensor():
    """The largest intermediate of joint_representation is (batch, n1, n2, d_z), not (batch, n1, n2, n3, d_z)."""
    attention = torch.rand(2, 5, 5, 50)
    values = [torch.rand(2, 5, 64), torch.rand(2, 5, 64), torch.rand(2, 50, 64)]
    seen = []

    real_einsum = torch.einsum

    def spy(equation, *operands):
        out = real_einsum(equation, *operands)
        seen.append(out.numel())
        return out

    torch.einsum = spy
    try:
        z = joint_representation(attention, values)
    finally:
        torch.einsum = real_einsum
    assert max(seen) <= 2 * 5 * 5 * 64
    explicit = torch.einsum("bijk,bid,bjd,bkd->bd", attention, *values)
    torch.testing.assert_close(z, explicit)


@pytest.mark.parametrize("tokens", [(5, 1, 1), (1, 5, 1), (1, 1, 1), (5, 1, 4), (1, 3, 4), (5, 3, 4)])
def test_single_token_modalities_factored_out_of_the_joint_representation_change_nothing(tokens):
    """A single-token modality's value multiplies the result instead of being summed over its one index: the
    same z as the explicit sum."""
    g = torch.Generator().manual_seed(0)
    attention = torch.rand(3, *tokens, generator=g, dtype=torch.float64)
    values = [torch.randn(3, n, 6, generator=g, dtype=torch.float64) for n in tokens]
    explicit = torch.einsum("bijk,bid,bjd,bkd->bd", attention, *values)
    torch.testing.assert_close(joint_representation(attention, values), explicit)


def test_full_interaction_count_follows_eq_hypothesis():
    count = full_interaction_parameters(frame_dim=64, token_dim=64, n_tokens=19, history_len=5, joint_dim=1024)
    assert count == (5 * 64) * (5 * 1) * (19 * 64) * 1024
    two = full_interaction_parameters(frame_dim=64, token_dim=64, n_tokens=19, history_len=5, joint_dim=1024,
                                      inputs="image+steering")
    assert two == (5 * 1) * (19 * 64) * 1024


@pytest.mark.parametrize(
    "field, value", [("inputs", "frames+radar"), ("hidden_dim", 10), ("slices", 0), ("dropout", 1.5)]
)
def test_bad_fusion_config_names_the_field(field, value):
    kwargs = {"hidden_dim": 8, "slices": 4, field: value}
    with pytest.raises(ConfigError, match=field):
        LTTDConfig(**kwargs)
