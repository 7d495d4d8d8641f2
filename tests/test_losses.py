"""Eq. 2-6 on tiny tensors, against values worked out by hand."""
import pytest
import torch

from losses import (affine_loss, deform_loss, era_warmup_weight, recon_max_loss, recon_sum_loss,
                    sparsity_loss, total_loss)


def t(x):
    return torch.tensor(x, dtype=torch.float32)


def test_recon_sum_is_mean_squared_error():
    # errors: (0.5-1)^2 = .25, (1.5-1)^2 = .25, 0, 0  -> mean 0.125
    o_sum, target = t([[0.5, 1.5], [1.0, 0.0]]), t([[1, 1], [1, 0]])
    assert recon_sum_loss(o_sum, target).item() == pytest.approx(0.125)


def test_recon_max_plain_and_with_release_clamp():
    o_max, target = t([[0.05, 0.3], [0.8, 0.0]]), t([[0, 0], [1, 0]])
    # plain: .0025 + .09 + .04 + 0 = .1325 / 4
    assert recon_max_loss(o_max, target).item() == pytest.approx(0.033125)
    # clamp 0.1 on outside points: max(.05,.1)^2=.01, .09, inside (1-.8)^2=.04, .01 -> .15/4
    assert recon_max_loss(o_max, target, outside_clamp=0.1).item() == pytest.approx(0.0375)


def test_clamp_gives_no_gradient_below_the_floor():
    o = t([[0.05, 0.3]]).requires_grad_()
    recon_sum_loss(o, t([[0, 0]]), outside_clamp=0.1).backward()
    assert o.grad[0, 0].item() == 0.0 and o.grad[0, 1].item() > 0.0


def test_inside_clamp_penalises_only_below_1_minus_c_and_o_sum_above_1():
    # inside clamp 0.1, by hand: inside 0.5 -> (0.9 - 0.5)^2 = .16; inside 0.95 -> 0 (at or
    # above 0.9); inside 1.5 (two parts overlap) -> (1.5 - 1)^2 = .25; outside 0.3 -> .09
    o_sum, target = t([[0.5, 0.95, 1.5, 0.3]]), t([[1, 1, 1, 0]])
    assert recon_sum_loss(o_sum, target, inside_clamp=0.1).item() == pytest.approx(0.5 / 4)
    assert recon_sum_loss(o_sum, target).item() == pytest.approx(0.5925 / 4)  # the paper's Eq. 2
    # Eq. 3's O_max: 0.92 and 0.9 are inside the clamp, 0.6 is short by 0.3
    o_max, target = t([[0.92, 0.9, 0.6]]), t([[1, 1, 1]])
    assert recon_max_loss(o_max, target, inside_clamp=0.1).item() == pytest.approx(0.09 / 3)
    # with the release's outside clamp too: outside 0.05 -> max(.05, .1)^2 = .01, 0.3 -> .09
    o, target = t([[0.05, 0.3, 0.95]]), t([[0, 0, 1]])
    assert recon_max_loss(o, target, outside_clamp=0.1, inside_clamp=0.1).item() == pytest.approx(0.1 / 3)


def test_inside_clamp_gives_no_gradient_on_a_covered_inside_point_and_0_is_the_paper():
    o = t([[0.5, 0.95, 1.5]]).requires_grad_()
    recon_sum_loss(o, t([[1, 1, 1]]), inside_clamp=0.1).backward()
    # d/dO of mean: 2 (O - 0.9) / 3 below, 0 in [0.9, 1], 2 (O - 1) / 3 above
    assert o.grad[0].tolist() == pytest.approx([2 * -0.4 / 3, 0.0, 2 * 0.5 / 3])
    o, target = t([[0.2, 0.97, 1.3, 0.4]]), t([[1, 1, 1, 0]])
    assert torch.equal(recon_sum_loss(o, target, inside_clamp=0.0), recon_sum_loss(o, target))


def test_deform_loss_is_mean_over_points_and_branches_of_squared_norm():
    # (B=1, N=2, P=2, 3): squared norms 1, 4 | 0, 3  -> mean 2
    offsets = t([[[[1, 0, 0], [0, 2, 0]], [[0, 0, 0], [1, 1, 1]]]])
    assert deform_loss(offsets).item() == pytest.approx(2.0)
    # weighted by G: (1*1)^2*1, 0, 0, (0.5)^2 * 3 = .75  -> 1.75 / 4
    weight = t([[[1.0, 0.0], [1.0, 0.5]]])
    assert deform_loss(offsets, weight).item() == pytest.approx(0.4375)


def test_sparsity_loss_on_a_hand_made_existence_matrix():
    # fractions per part: (1+0)/2 = .5, (0+.5)/2 = .25; -((.5)^2 + (.75)^2) / 2 = -0.40625
    existence = t([[1.0, 0.0], [0.0, 0.5]])
    assert sparsity_loss(existence).item() == pytest.approx(-0.40625)


def test_sparsity_pushes_rare_parts_harder():
    existence = t([[0.9, 0.1], [0.9, 0.1]]).requires_grad_()
    sparsity_loss(existence).backward()
    g = existence.grad[0]
    # d/dP of -(1-m)^2/2 averaged over B=2: (1-m)/2 -> 0.05 for the common part, 0.45 for the rare
    assert g[0].item() == pytest.approx(0.05) and g[1].item() == pytest.approx(0.45)


def test_linear_sparsity_charges_every_existence_alike():
    # Not Eq. 5 (an option, `--sparsity linear`): E_i E_V P_i. On the hand-made matrix above
    # the fractions are .5 and .25, so (0.5 + 0.25) / 2 = 0.375
    assert sparsity_loss(t([[1.0, 0.0], [0.0, 0.5]]), "linear").item() == pytest.approx(0.375)
    existence = t([[0.9, 0.1], [0.9, 0.1]]).requires_grad_()
    sparsity_loss(existence, "linear").backward()
    # d/dP of m/2 averaged over B=2: 1/4 for the common part and the rare one alike, which is
    # Eq. 5's gradient where a part is on half the shapes ((1 - 0.5)/2 = 0.25, the test above)
    assert existence.grad[0].tolist() == pytest.approx([0.25, 0.25])
    with pytest.raises(ValueError, match="sparsity form"):
        sparsity_loss(existence, "square")


def test_total_loss_passes_the_sparsity_form_on():
    o, target, offsets = t([[1.0]]), t([[1]]), t([[[[0.0, 0, 0]]]])
    _, paper = total_loss(o, o, target, offsets, t([[0.5]]), gamma=0.02)
    _, linear = total_loss(o, o, target, offsets, t([[0.5]]), gamma=0.02, sparsity="linear")
    assert paper["sparse"] == pytest.approx(-0.25) and linear["sparse"] == pytest.approx(0.5)


def test_total_loss_weights_alpha_beta_gamma():
    o_sum, o_max, target = t([[0.5, 1.5]]), t([[0.5, 1.0]]), t([[1, 1]])
    offsets = t([[[[0.1, 0, 0], [0, 0, 0]]]])  # (1, 1, 2, 3): mean sq norm = 0.005
    existence = t([[0.5]])  # sparse = -(0.5)^2 = -0.25
    loss, terms = total_loss(o_sum, o_max, target, offsets, existence, gamma=0.02)
    # recon_sum = (.25+.25)/2 = .25; recon_max = (.25+0)/2 = .125
    expected = 0.25 + 0.1 * 0.125 + 100 * 0.005 + 0.02 * -0.25
    assert loss.item() == pytest.approx(expected)
    assert terms == pytest.approx({"recon_sum": 0.25, "recon_max": 0.125,
                                   "deform": 0.005, "sparse": -0.25})
    # the per-era warm-up scales only the regularisers
    scaled, _ = total_loss(o_sum, o_max, target, offsets, existence, gamma=0.02,
                           regulariser_scale=0.5)
    assert scaled.item() == pytest.approx(0.25 + 0.0125 + 0.5 * (0.5 - 0.005))


def test_era_warmup_ramps_from_a_thousandth_to_one():
    assert era_warmup_weight(0, 1000) == pytest.approx(0.001)
    assert era_warmup_weight(999, 1000) == pytest.approx(1.0)
    # stage 3 of 0..9: 0.001 ** (1 - 3/9) = 0.01
    assert era_warmup_weight(350, 1000) == pytest.approx(0.01)


def test_affine_loss_is_the_mean_square_of_the_offset_from_the_identity():
    # (B=1, N=2, 3, 4): branch 0 is the identity (offset 0); branch 1 translates x by 0.5 and
    # scales y by 1 - 0.25: squares .25 + .0625 over 24 entries
    offset = torch.zeros(1, 2, 3, 4)
    offset[0, 1, 0, 3], offset[0, 1, 1, 1] = 0.5, -0.25
    assert affine_loss(offset).item() == pytest.approx(0.3125 / 24)


def test_total_loss_adds_the_affine_term_only_when_weighted():
    o_sum, o_max, target = t([[0.5, 1.5]]), t([[0.5, 1.0]]), t([[1, 1]])
    offsets, existence = torch.zeros(1, 1, 2, 3), t([[0.5]])
    affine_offset = torch.full((1, 1, 3, 4), 0.5)  # L_affine = 0.25
    plain, _ = total_loss(o_sum, o_max, target, offsets, existence, gamma=0.02)
    logged, terms = total_loss(o_sum, o_max, target, offsets, existence, gamma=0.02,
                               affine_offset=affine_offset)
    assert logged.item() == plain.item() and terms["affine"] == pytest.approx(0.25)
    weighted, _ = total_loss(o_sum, o_max, target, offsets, existence, gamma=0.02,
                             affine_offset=affine_offset, affine_weight=2.0, regulariser_scale=0.5)
    # the warm-up scales it like beta and gamma: 0.5 * (0.02 * -0.25 + 2 * 0.25) on top of the recon
    assert weighted.item() == pytest.approx(0.25 + 0.0125 + 0.5 * (-0.005 + 0.5))
