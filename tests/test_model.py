"""encoder.py and branches.py: shapes, the branch equations, batching and revive(i)."""
import pytest
import torch
from torch.nn import functional as F

import branches
from branches import DEFORMER_SLOPE, Branches, DAENet
from encoder import Encoder, EncoderOutput
from losses import total_loss

N, H = 3, 8


def random_code(B, n=N, identity=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    affine = torch.eye(3, 4).expand(B, n, 3, 4).clone()
    if not identity:
        affine = affine + 0.3 * torch.randn(B, n, 3, 4, generator=g)
    return EncoderOutput(affine=affine, latent=torch.rand(B, n, 4, generator=g),
                         existence=torch.rand(B, n, generator=g))


def perturb_(module, seed=1):
    """Give every parameter random values, so no test passes because of the initial values."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(0.5 * torch.randn(p.shape, generator=g))


@pytest.mark.parametrize("R", [16, 32, 64])
def test_encoder_outputs_for_every_resolution(R):
    enc = Encoder(n_branches=5, resolution=R, width=2)
    out = enc((torch.rand(2, R, R, R) > 0.5).float())
    assert out.affine.shape == (2, 5, 3, 4) and out.latent.shape == (2, 5, 4)
    assert out.existence.shape == (2, 5)
    assert ((out.existence >= 0) & (out.existence <= 1)).all()
    # A_i = [I | 0] + an offset in [-0.5, 0.5]
    assert (out.affine - torch.eye(3, 4)).abs().max() <= 0.5


def test_affine_bounds_scale_the_offset_from_the_identity():
    """A_i = [I | 0] + (sigmoid(.) - 0.5) * bound / 0.5 (encoder.RELEASE_AFFINE_BOUND): with the
    pose head's output fixed at log 3, sigmoid = 3/4, so every entry of A_i - [I | 0] is 1/4
    of its bound's range: 0.125 for the 3 x 3 part with affine_bound 0.25, 0.5 for the
    translation with translation_bound 1.0; an output of 0 gives A_i = [I | 0] at any bound."""
    voxels = (torch.rand(2, 16, 16, 16) > 0.5).float()
    enc = Encoder(n_branches=2, resolution=16, width=2, affine_bound=0.25, translation_bound=1.0)
    with torch.no_grad():
        enc.pose_head.weight.zero_()
        enc.pose_head.bias.fill_(torch.log(torch.tensor(3.0)).item())
    offset = enc(voxels).affine - torch.eye(3, 4)
    expected = torch.tensor([0.125, 0.125, 0.125, 0.5]).expand(2, 2, 3, 4)
    assert torch.allclose(offset, expected, atol=1e-6)
    with torch.no_grad():
        enc.pose_head.bias.zero_()
    assert torch.equal(enc(voxels).affine, torch.eye(3, 4).expand(2, 2, 3, 4))
    # the release's bound: the same head output moves each entry by 1/4 of 1, i.e. 0.25
    release = Encoder(n_branches=2, resolution=16, width=2)
    release.load_state_dict(enc.state_dict())
    with torch.no_grad():
        release.pose_head.bias.fill_(torch.log(torch.tensor(3.0)).item())
    assert torch.allclose(release(voxels).affine - torch.eye(3, 4), torch.tensor(0.25), atol=1e-6)
    with pytest.raises(ValueError, match="affine_bound > 0"):
        Encoder(2, resolution=16, translation_bound=0.0)


def test_existence_temperature_sharpens_p_i_about_its_half_line():
    """P_i = sigmoid((logit_i - 8) / T_i) (encoder.RELEASE_EXISTENCE_TEMPERATURE): with the
    existence head's output fixed at 8 + x, so that logit - 8 = x, T = 1 (the release) gives
    sigmoid(x) and T = 0.25 gives sigmoid(4x): x = 1 goes 0.7311 -> 0.9820, x = -1 goes
    0.2689 -> 0.0180, and x = 0 stays 0.5 at any T."""
    enc = Encoder(n_branches=3, resolution=16, width=2)
    voxels = (torch.rand(2, 16, 16, 16) > 0.5).float()
    with torch.no_grad():
        enc.existence_head.weight.zero_()
        enc.existence_head.bias.copy_(torch.tensor([9.0, 7.0, 8.0]))
    assert torch.equal(enc.existence_temperature, torch.ones(3))  # a new encoder is the release's
    assert torch.allclose(enc(voxels).existence, torch.tensor([0.7311, 0.2689, 0.5]).expand(2, 3), atol=1e-4)
    enc.existence_temperature.fill_(0.25)
    assert torch.allclose(enc(voxels).existence, torch.tensor([0.9820, 0.0180, 0.5]).expand(2, 3), atol=1e-4)
    enc.existence_temperature[0] = 1.0  # one T_i per branch
    assert torch.allclose(enc(voxels).existence, torch.tensor([0.7311, 0.0180, 0.5]).expand(2, 3), atol=1e-4)


def test_revive_sets_its_branchs_existence_temperature_back_to_one():
    """At T_i = 0.25 a revived branch would start at sigmoid(-8 / 0.25) ~ 1e-14, with no
    gradient to grow by: revive(i) starts it at the release's T_i = 1 (P_i ~ 3e-4)."""
    model = DAENet(n_branches=3, resolution=16, encoder_width=2, hidden=H)
    model.encoder.existence_temperature.fill_(0.25)
    model.revive(1)
    assert torch.equal(model.encoder.existence_temperature, torch.tensor([0.25, 1.0, 0.25]))


def test_the_existence_temperature_is_saved_with_the_weights():
    """A model is scored with the T_i it was trained with: T_i are in the state dict."""
    enc = Encoder(n_branches=2, resolution=16, width=2)
    enc.existence_temperature.fill_(0.25)
    again = Encoder(n_branches=2, resolution=16, width=2)
    again.load_state_dict(enc.state_dict())
    assert torch.equal(again.existence_temperature, torch.full((2,), 0.25))


def test_template_temperature_sharpens_g_i_about_its_half_line():
    """G_i = sigmoid(g_i / T_G) (branches.RELEASE_TEMPLATE_TEMPERATURE): with each template's
    last layer fixed at the constant logit g_i = 1, -1, 0, T_G = 1 (the paper) gives
    sigmoid(g): 0.7311, 0.2689, 0.5, and T_G = 0.5 gives sigmoid(2g): 0.8808, 0.1192, 0.5,
    for every branch at once; revive(i) leaves T_G alone (it is one number for all N)."""
    model = DAENet(n_branches=3, resolution=16, encoder_width=2, hidden=H)
    with torch.no_grad():
        model.branches.template.weights[2].zero_()
        model.branches.template.biases[2].copy_(torch.tensor([[1.0], [-1.0], [0.0]]))
    p_hat = torch.rand(3, 5, 3) - 0.5  # (N, M, 3)
    assert torch.equal(model.branches.template_temperature, torch.tensor(1.0))  # a new model is the paper's
    expected = lambda values: torch.tensor(values).view(3, 1).expand(3, 5)
    assert torch.allclose(model.branches.templates(p_hat), expected([0.7311, 0.2689, 0.5]), atol=1e-4)
    model.branches.template_temperature.fill_(0.5)
    assert torch.allclose(model.branches.templates(p_hat), expected([0.8808, 0.1192, 0.5]), atol=1e-4)
    model.revive(1)
    assert torch.equal(model.branches.template_temperature, torch.tensor(0.5))


def test_template_temperature_one_computes_the_paper_s_g_i_bit_for_bit():
    """T_G = 1 divides by exactly 1: the whole forward pass is the plain sigmoid's."""
    model = DAENet(n_branches=3, resolution=16, encoder_width=2, hidden=H)
    perturb_(model)
    voxels, points = (torch.rand(2, 16, 16, 16) > 0.5).float(), torch.rand(2, 7, 3) - 0.5
    out = model(voxels, points)
    code = model.encoder(voxels)
    p_local = torch.einsum("bnij,bpj->nbpi", code.affine[..., :3], points) + code.affine[..., 3].transpose(0, 1).unsqueeze(2)
    p_hat = p_local + model.branches.deform(p_local, code.latent)
    plain = torch.sigmoid(model.branches.template(p_hat.reshape(3, 14, 3))).view(3, 2, 7).transpose(0, 1)
    assert torch.equal(out.template_occupancy, plain)


def test_the_template_temperature_is_saved_with_the_weights():
    """A model is scored with the T_G it was trained with: T_G is in the state dict."""
    model = DAENet(n_branches=2, resolution=16, encoder_width=2, hidden=H)
    model.branches.template_temperature.fill_(0.5)
    again = DAENet(n_branches=2, resolution=16, encoder_width=2, hidden=H)
    again.load_state_dict(model.state_dict())
    assert torch.equal(again.branches.template_temperature, torch.tensor(0.5))


def test_encoder_rejects_bad_resolution_and_shape():
    with pytest.raises(ValueError, match="one of"):
        Encoder(4, resolution=20)
    with pytest.raises(ValueError, match="expects voxels"):
        Encoder(4, resolution=16)(torch.zeros(1, 32, 32, 32))


def test_identity_affine_and_zero_offsets_give_the_template():
    br = Branches(N, H)
    perturb_(br)
    points = torch.rand(2, 7, 3) - 0.5
    code = random_code(2, identity=True)
    code.existence = torch.ones(2, N)
    out = br(points, code, deform=False)  # affine-only model: dp = 0
    assert out.offsets.abs().max() == 0
    assert out.affine_offset.abs().max() == 0  # A_i - [I | 0], what losses.affine_loss weighs
    # G_i queried directly at the same points, in the same (N, B*P, 3) layout
    direct = br.templates(points.reshape(1, 14, 3).expand(N, -1, -1).contiguous())
    direct = direct.view(N, 2, 7).transpose(0, 1)  # (B, N, P)
    assert torch.equal(out.part_occupancy, direct)  # O_i(p) = 1 * G_i(p), exactly
    # with D_i whose last layer is zero, the deformed path gives the same
    with torch.no_grad():
        br.deformer.weights[-1].zero_()
        br.deformer.biases[-1].zero_()
    assert torch.equal(br(points, code, deform=True).part_occupancy, direct)


def reference_branch_loop(br, points, code):
    """A plain per-branch loop on the same weights: the paper's equations, one part at a time."""
    B, P, _ = points.shape
    o = torch.zeros(B, br.n_branches, P)
    for b in range(B):
        for i in range(br.n_branches):
            A = code.affine[b, i]
            p_local = points[b] @ A[:, :3].T + A[:, 3]  # A_i p'
            h = p_local @ br.deformer.weights[0][i] + code.latent[b, i] @ br.deformer_latent[i] \
                + br.deformer.biases[0][i]
            h = F.leaky_relu(h, DEFORMER_SLOPE)
            h = F.leaky_relu(h @ br.deformer.weights[1][i] + br.deformer.biases[1][i], DEFORMER_SLOPE)
            p_hat = p_local + h @ br.deformer.weights[2][i] + br.deformer.biases[2][i]
            g = F.relu(p_hat @ br.template.weights[0][i] + br.template.biases[0][i])
            g = F.relu(g @ br.template.weights[1][i] + br.template.biases[1][i])
            g = torch.sigmoid(g @ br.template.weights[2][i] + br.template.biases[2][i]).squeeze(-1)
            o[b, i] = code.existence[b, i] * g
    return o


def test_batched_branches_equal_a_per_branch_loop():
    br = Branches(N, H)
    perturb_(br)
    points, code = torch.rand(2, 11, 3) - 0.5, random_code(2)
    out = br(points, code)
    assert torch.allclose(out.part_occupancy, reference_branch_loop(br, points, code), atol=1e-6)


def test_batched_branches_have_the_loops_gradients():
    """The batched layers work in place (branches.BranchMLP); backward must not notice."""
    br = Branches(N, H)
    perturb_(br)
    points, code = torch.rand(2, 11, 3) - 0.5, random_code(2)
    weights = torch.rand(2, N, 11)  # a loss that weighs every O_i differently
    (br(points, code).part_occupancy * weights).sum().backward()
    batched = [p.grad.clone() for p in br.parameters()]
    br.zero_grad()
    (reference_branch_loop(br, points, code) * weights).sum().backward()
    for name, p, g in zip([n for n, _ in br.named_parameters()], br.parameters(), batched):
        assert torch.allclose(g, p.grad, atol=1e-5), f"gradient of {name} differs"


# (N, m, k, n) of every rule of branches.batched_product: wide, few columns, an outer product
PRODUCT_SHAPES = [(2, 9, 3, 5), (2, 9, 5, 1), (2, 9, 5, 3), (2, 9, 1, 5), (2, 2, 5, 3)]


@pytest.mark.parametrize("shape", PRODUCT_SHAPES)
def test_batched_product_is_the_matmul_in_every_orientation(shape):
    N, m, k, n = shape
    a, b = torch.randn(N, m, k, dtype=torch.float64), torch.randn(N, k, n, dtype=torch.float64)
    bias = torch.randn(N, 1, n, dtype=torch.float64)
    assert torch.allclose(branches.batched_product(a, b), a @ b, atol=1e-12)
    assert torch.allclose(branches.batched_product(a, b, bias), bias + a @ b, atol=1e-12)


@pytest.mark.parametrize("shape", PRODUCT_SHAPES)
def test_a_layers_gradients_are_exact(shape):
    """_Layer's hand-written backward against finite differences (torch.autograd.gradcheck)."""
    N, m, k, n = shape
    bias, x, w = (torch.randn(*s, dtype=torch.float64, requires_grad=True)
                  for s in [(N, 1, n), (N, m, k), (N, k, n)])
    assert torch.autograd.gradcheck(branches._Layer.apply, (bias, x, w))


def test_float32_layers_take_the_products_and_bfloat16_ones_plain_baddbmm():
    bias, x, w = torch.randn(3, 1, 1), torch.randn(3, 40, 8), torch.randn(3, 8, 1, requires_grad=True)
    out = branches.layer(bias, x, w)
    assert type(out.grad_fn).__name__ == "_LayerBackward"  # the oriented products ran
    assert out.is_contiguous() and torch.allclose(out, torch.baddbmm(bias, x, w), atol=1e-5)
    with torch.autocast("cpu", dtype=torch.bfloat16):  # a bfloat16 step: to the bit as before
        assert torch.equal(branches.layer(bias, x, w), torch.baddbmm(bias, x, w))


def test_o_sum_and_o_max_and_absent_parts():
    br = Branches(N, H)
    perturb_(br)
    points, code = torch.rand(2, 9, 3) - 0.5, random_code(2)
    out = br(points, code)
    O = code.existence.unsqueeze(-1) * out.template_occupancy  # P_i * G_i
    assert torch.allclose(out.part_occupancy, O)
    assert torch.allclose(out.o_sum, O.sum(1)) and torch.allclose(out.o_max, O.max(1).values)
    # a branch with P_i = 0 contributes nothing, whatever its template says
    code.existence[:, 1] = 0.0
    before = br(points, code)
    with torch.no_grad():
        for w in br.template.weights:
            w[1].normal_()
    after = br(points, code)
    assert torch.equal(before.o_sum, after.o_sum) and torch.equal(before.o_max, after.o_max)
    assert (after.part_occupancy[:, 1] == 0).all()


def test_revive_changes_exactly_branch_i():
    model = DAENet(n_branches=4, resolution=16, encoder_width=2, hidden=H)
    perturb_(model)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    i = 2
    model.revive(i)
    after = model.state_dict()
    rows = {"encoder.existence_head": slice(i, i + 1), "encoder.pose_head": slice(16 * i, 16 * i + 16)}
    changed_somewhere = 0
    for name, old in before.items():
        new = after[name]
        head = next((h for h in rows if name.startswith(h)), None)
        if name.startswith("branches.") and old.dim() > 0:  # T_G, one number for all, is not
            mask = torch.zeros_like(old, dtype=torch.bool)
            mask[i] = True  # branch-major: index i of dimension 0
        elif head is not None:
            mask = torch.zeros_like(old, dtype=torch.bool)
            mask[rows[head]] = True
        else:
            assert torch.equal(old, new), f"{name} changed but is not branch {i}'s"
            continue
        assert torch.equal(old[~mask], new[~mask]), f"{name}: another branch's values changed"
        assert not torch.equal(old[mask], new[mask]), f"{name}: branch {i}'s values were kept"
        changed_somewhere += 1
    assert changed_somewhere == len([k for k, v in before.items() if k.startswith("branches.") and v.dim()]) + 4


@pytest.mark.parametrize("template_latent", [False, True])
def test_branch_entries_name_exactly_the_weights_revive_redraws(template_latent):
    # TrainConfig.keep_adam restarts the Adam moments of these entries: they must be the
    # ones revive(i) re-draws, no more and no fewer
    model = DAENet(n_branches=4, resolution=16, encoder_width=2, hidden=H, template_latent=template_latent)
    with torch.no_grad():
        for w in model.parameters():
            w.fill_(7.0)  # no draw or zero of revive gives 7
    i = 1
    named = {id(w): torch.zeros_like(w, dtype=torch.bool) for w in model.parameters()}
    for w, index in model.branch_entries(i):
        named[id(w)][index] = True
    model.revive(i)
    for name, w in model.named_parameters():
        assert torch.equal(w != 7.0, named[id(w)]), name


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    model = DAENet(n_branches=N, resolution=16, encoder_width=2, hidden=H)
    voxels = (torch.rand(2, 16, 16, 16) > 0.7).float()
    points = torch.rand(2, 32, 3) - 0.5
    out = model(voxels, points)
    loss, _ = total_loss(out.o_sum, out.o_max, (torch.rand(2, 32) > 0.5).float(), out.offsets,
                         out.existence, gamma=0.01)
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient reaches {name}"


def test_query_templates_in_canonical_frame():
    model = DAENet(n_branches=N, resolution=16, encoder_width=2, hidden=H)
    grid = torch.rand(5, 3) - 0.5
    g = model.query_templates(grid)
    assert g.shape == (N, 5)
    assert torch.allclose(g[1], model.branches.templates(grid.expand(N, -1, -1).contiguous())[1])
