"""Function-preserving re-parameterisations of V (the function-equivalence attacks' arithmetic).

A change of V's output coordinates that the projector undoes leaves every action as it was:

    V'(x) = A V(x) + c,   P'(h) = P(A^+ (h - c))        (A^+ A = I)

What each backbone admits inside its own architecture (guardvla/models/vision.py):

- **SmallCNN** (conv, GroupNorm(8), GELU stages): permutations of a stage's channels that map GroupNorm groups to
  groups (whole groups, and channels inside each), applied to that conv's outputs, its GroupNorm's affine and the
  next conv's inputs; and widening by duplication (every channel twice inside its group keeps each group's mean
  and variance, so the GroupNorm output of the originals is unchanged; the next layer splits its weight between
  the copies). At the last stage a copy's GroupNorm affine may be anything: a dummy channel the projector ignores.
- **ViTs** (SigLIP, DINOv2; pre-LayerNorm residual stream): a permutation of the residual stream (LayerNorm is
  permutation-equivariant), and an orthogonal rotation Q with Q 1 = 1 once every LayerNorm's gain and bias are
  folded into the linear layers that read it (and DINOv2's layer scales into the layers that write): centring
  and RMS normalisation then commute with Q. The last LayerNorm's gain is folded into the projector.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from guardvla.config import GuardVLAError
from guardvla.models import VLA
from guardvla.models.vision import FusedViT, SigLIPViT, SmallCNN


def generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed))


# --- V's output boundary: the view embedding and the projector's first layer ------------------------------------
def first_projector_layer(model: VLA) -> nn.Linear:
    p = model.projector
    layer = p[0] if isinstance(p, nn.Sequential) else p
    if not isinstance(layer, nn.Linear):
        raise GuardVLAError(f"the {model.family} projector does not start with a linear layer: no re-parameterisation")
    return layer


@torch.no_grad()
def reparam_output(model: VLA, a: torch.Tensor, c: torch.Tensor, a_pinv: torch.Tensor, raw: bool = True) -> None:
    """V's new output is A y + c (y: V's old output before the view embedding when ``raw``): the view embedding
    becomes A e, the projector's first layer W -> W A^+, b -> b - W A^+ c."""
    vision = model.vision
    e = vision.view_embed.data.double()  # (NV, 1, D)
    vision.view_embed = nn.Parameter((e @ a.T).to(vision.view_embed.dtype))
    lin = first_projector_layer(model)
    w = lin.weight.data.double() @ a_pinv
    b = lin.bias.data.double() - w @ c
    new = nn.Linear(w.shape[1], w.shape[0]).to(lin.weight.dtype)
    new.weight.data.copy_(w)
    new.bias.data.copy_(b)
    if isinstance(model.projector, nn.Sequential):
        model.projector[0] = new
    else:
        model.projector = new
    vision.out_dim = int(a.shape[0])


def group_permutation(channels: int, groups: int, gen: torch.Generator) -> torch.Tensor:
    """A random permutation of ``channels`` that maps the ``groups`` contiguous groups onto each other."""
    size = channels // groups
    order = torch.randperm(groups, generator=gen)
    return torch.cat([g * size + torch.randperm(size, generator=gen) for g in order])


# --- the CNN ----------------------------------------------------------------------------------------------------
def cnn_stages(vision: SmallCNN) -> list[tuple[nn.Conv2d, nn.GroupNorm]]:
    mods = list(vision.net)
    return [(mods[i], mods[i + 1]) for i in range(0, len(mods), 3)]


@torch.no_grad()
def permute_cnn(model: VLA, gen: torch.Generator) -> dict:
    """Every stage's channels permuted group to group; V's output comes out permuted, the projector undoes it."""
    vision = model.vision
    stages = cnn_stages(vision)
    perm = None
    for i, (conv, gn) in enumerate(stages):
        if perm is not None:  # this conv reads the previous stage's permuted channels
            conv.weight.data = conv.weight.data[:, perm]
        perm = group_permutation(conv.out_channels, gn.num_groups, gen)
        _permute_stage(conv, gn, perm)
    d = stages[-1][0].out_channels
    a = torch.eye(d, dtype=torch.float64)[perm]
    # V's tokens are pooled GELU outputs (permuted now) plus the view embedding: permute that, undo in P
    reparam_output(model, a, torch.zeros(d, dtype=torch.float64), a.T)
    return {"stages": len(stages), "output_channels": d}


@torch.no_grad()
def widen_cnn(model: VLA, gen: torch.Generator, dummy_scale: float = 1.0) -> dict:
    """Every stage's channels duplicated inside their GroupNorm group (inner stages: the next conv splits its weight
    between the copies at random); at the last stage the copies are dummies with a random GroupNorm affine that the
    projector gives no weight. Then the whole V output is permuted group to group."""
    vision = model.vision
    stages = cnn_stages(vision)
    src = None  # the old channel each new channel of the previous stage copies
    split = None
    new_layers: list[nn.Module] = []
    last = len(stages) - 1
    for i, (conv, gn) in enumerate(stages):
        c, g = conv.out_channels, gn.num_groups
        size = c // g
        # new channel (group j, slot t in [0, 2 size)) copies old channel j * size + t % size
        idx = torch.arange(2 * c)
        copy_of = (idx // (2 * size)) * size + (idx % (2 * size)) % size
        is_copy = (idx % (2 * size)) >= size
        w = conv.weight.data[copy_of]
        if src is not None:
            w = w[:, src] * split.view(1, -1, 1, 1)
        new_conv = nn.Conv2d(w.shape[1], 2 * c, conv.kernel_size, conv.stride, conv.padding).to(w.dtype)
        new_conv.weight.data.copy_(w)
        new_conv.bias.data.copy_(conv.bias.data[copy_of])
        new_gn = nn.GroupNorm(g, 2 * c, eps=gn.eps).to(w.dtype)
        new_gn.weight.data.copy_(gn.weight.data[copy_of])
        new_gn.bias.data.copy_(gn.bias.data[copy_of])
        if i == last:  # dummies: any affine (their pre-norm values are copies, so the groups' statistics hold)
            n = int(is_copy.sum())
            sign = torch.where(torch.rand(n, generator=gen) < 0.5, -1.0, 1.0)
            scale = sign * (0.5 + torch.rand(n, generator=gen)) * dummy_scale
            new_gn.weight.data[is_copy] = (gn.weight.data[copy_of[is_copy]] * scale).to(w.dtype)
            new_gn.bias.data[is_copy] = (torch.randn(n, generator=gen) * 0.5).to(w.dtype)
        else:  # the next conv splits each old input between its two copies
            frac = torch.rand(c, generator=gen) * 0.8 + 0.1
            split = torch.where(is_copy, 1 - frac[copy_of], frac[copy_of])
        src = copy_of
        new_layers += [new_conv, new_gn, nn.GELU()]
    vision.net = nn.Sequential(*new_layers)
    c_old = stages[-1][0].out_channels
    keep = (~is_copy).nonzero().flatten()  # the last stage's originals, in order of their old channel
    keep = keep[torch.argsort(copy_of[keep])]
    perm = group_permutation(2 * c_old, stages[-1][1].num_groups, gen)
    # new output o = (widened output)[perm]; the originals y_j sit at new position inv[keep[j]]
    inv = torch.empty_like(perm)
    inv[perm] = torch.arange(len(perm))
    _permute_stage(*cnn_stages(vision)[-1], perm)
    a = torch.zeros(2 * c_old, c_old, dtype=torch.float64)  # o = A y on the originals; dummies are not in A's image
    a[inv[keep], torch.arange(c_old)] = 1.0
    # the view embedding of a dummy channel: anything (random), the projector never reads it
    e = vision.view_embed.data.double()
    e_new = e @ a.T
    dummy = torch.ones(2 * c_old, dtype=torch.bool)
    dummy[inv[keep]] = False
    e_new[..., dummy] = torch.randn(e.shape[0], 1, int(dummy.sum()), generator=gen, dtype=torch.float64) * e.std()
    reparam_output(model, a, torch.zeros(2 * c_old, dtype=torch.float64), a.T)
    vision.view_embed = nn.Parameter(e_new.to(vision.view_embed.dtype))
    return {"stages": len(stages), "output_channels": 2 * c_old, "dummy_channels": int(dummy.sum())}


def _permute_stage(conv: nn.Conv2d, gn: nn.GroupNorm, perm: torch.Tensor) -> None:
    """A stage's output channels in the order ``perm``: its conv's filters and its GroupNorm's affine."""
    conv.weight.data, conv.bias.data = conv.weight.data[perm], conv.bias.data[perm]
    gn.weight.data, gn.bias.data = gn.weight.data[perm], gn.bias.data[perm]


# --- the ViTs ---------------------------------------------------------------------------------------------------
def _vit_parts(vit: nn.Module) -> dict:
    """The residual-stream parameters of a transformers SigLIP or DINOv2 vision model."""
    if hasattr(vit, "post_layernorm"):  # SigLIP
        emb = vit.embeddings
        layers = [(l.layer_norm1, [l.self_attn.q_proj, l.self_attn.k_proj, l.self_attn.v_proj], l.self_attn.out_proj,
                   None, l.layer_norm2, l.mlp.fc1, l.mlp.fc2, None) for l in vit.encoder.layers]
        return {"conv": emb.patch_embedding, "vectors": [(emb.position_embedding, "weight")], "layers": layers,
                "final": vit.post_layernorm}
    if hasattr(vit, "layernorm") and hasattr(vit.embeddings, "cls_token"):  # DINOv2
        emb = vit.embeddings
        layers = [(l.norm1, [l.attention.q_proj, l.attention.k_proj, l.attention.v_proj], l.attention.o_proj,
                   l.layer_scale1, l.norm2, l.mlp.fc1, l.mlp.fc2, l.layer_scale2) for l in vit.encoder.layer]
        return {"conv": emb.patch_embeddings.projection,
                "vectors": [(emb, "cls_token"), (emb, "mask_token"), (emb, "position_embeddings")],
                "layers": layers, "final": vit.layernorm}
    raise GuardVLAError(f"{type(vit).__name__} is not a SigLIP or DINOv2 vision model: no residual-stream map")


@torch.no_grad()
def _fold_ln(ln: nn.LayerNorm, readers: list[nn.Linear]) -> None:
    g, b = ln.weight.data.double(), ln.bias.data.double()
    for lin in readers:
        w = lin.weight.data.double()
        lin.bias.data = (lin.bias.data.double() + w @ b).to(lin.bias.dtype)
        lin.weight.data = (w * g).to(lin.weight.dtype)
    ln.weight.data.fill_(1.0)
    ln.bias.data.zero_()


@torch.no_grad()
def _fold_scale(scale: nn.Module | None, writer: nn.Linear) -> None:
    if scale is None:
        return
    lam = scale.lambda1.data.double()
    writer.weight.data = (writer.weight.data.double() * lam[:, None]).to(writer.weight.dtype)
    writer.bias.data = (writer.bias.data.double() * lam).to(writer.bias.dtype)
    scale.lambda1.data.fill_(1.0)


@torch.no_grad()
def transform_vit(vit: nn.Module, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotate the residual stream by ``q`` (orthogonal, q @ 1 = 1) after folding every LayerNorm's affine into its
    readers (and layer scales into their writers). Returns (gain, bias) of the final LayerNorm, folded out too: the
    model's new output is q @ n, where the old one was gain * n + bias."""
    parts = _vit_parts(vit)
    qd = q.double()
    for ln1, qkv, out, ls1, ln2, fc1, fc2, ls2 in parts["layers"]:
        _fold_ln(ln1, qkv)
        _fold_ln(ln2, [fc1])
        _fold_scale(ls1, out)
        _fold_scale(ls2, fc2)
        for lin in (*qkv, fc1):  # readers: W -> W q^T
            lin.weight.data = (lin.weight.data.double() @ qd.T).to(lin.weight.dtype)
        for lin in (out, fc2):  # writers: W -> q W, b -> q b
            lin.weight.data = (qd @ lin.weight.data.double()).to(lin.weight.dtype)
            lin.bias.data = (qd @ lin.bias.data.double()).to(lin.bias.dtype)
    conv = parts["conv"]
    w = conv.weight.data.double()
    conv.weight.data = torch.einsum("oi,i...->o...", qd, w).to(conv.weight.dtype)
    conv.bias.data = (qd @ conv.bias.data.double()).to(conv.bias.dtype)
    for owner, name in parts["vectors"]:
        p = getattr(owner, name)
        p.data = (p.data.double() @ qd.T).to(p.dtype)
    final = parts["final"]
    gain, bias = final.weight.data.double().clone(), final.bias.data.double().clone()
    final.weight.data.fill_(1.0)
    final.bias.data.zero_()
    return gain, bias


def random_rotation(d: int, gen: torch.Generator) -> torch.Tensor:
    """A random orthogonal matrix that fixes the all-ones direction (so that LayerNorm's centring commutes)."""
    ones = torch.ones(d, 1, dtype=torch.float64) / d ** 0.5
    z = torch.randn(d, d, generator=gen, dtype=torch.float64)
    z = z - ones @ (ones.T @ z)  # columns in the complement of 1
    u, _ = torch.linalg.qr(torch.cat([ones, z[:, : d - 1]], dim=1))  # u[:, 0] = +-ones
    basis = u[:, 1:]  # orthonormal basis of 1-perp
    r, _ = torch.linalg.qr(torch.randn(d - 1, d - 1, generator=gen, dtype=torch.float64))
    return ones @ ones.T + basis @ r @ basis.T


def vit_towers(vision: nn.Module) -> list[nn.Module]:
    if isinstance(vision, FusedViT):
        return [vision.dino, vision.siglip]
    if isinstance(vision, SigLIPViT):
        return [vision.siglip]
    raise GuardVLAError(f"{type(vision).__name__} has no ViT residual stream to rotate (a CNN admits permutations: "
                        "the permute attack)")


@torch.no_grad()
def permute_vit_tower(vit: nn.Module, perm: torch.Tensor) -> None:
    """The residual stream's channels permuted: LayerNorms, layer scales and writers' rows by ``perm``, readers'
    columns likewise (LayerNorm is permutation-equivariant: nothing to fold); the output comes out permuted."""
    parts = _vit_parts(vit)
    for ln1, qkv, out, ls1, ln2, fc1, fc2, ls2 in parts["layers"]:
        for mod in (ln1, ln2):
            mod.weight.data, mod.bias.data = mod.weight.data[perm], mod.bias.data[perm]
        for ls in (ls1, ls2):
            if ls is not None:
                ls.lambda1.data = ls.lambda1.data[perm]
        for lin in (*qkv, fc1):
            lin.weight.data = lin.weight.data[:, perm]
        for lin in (out, fc2):
            lin.weight.data, lin.bias.data = lin.weight.data[perm], lin.bias.data[perm]
    final = parts["final"]
    final.weight.data, final.bias.data = final.weight.data[perm], final.bias.data[perm]
    conv = parts["conv"]
    conv.weight.data, conv.bias.data = conv.weight.data[perm], conv.bias.data[perm]
    for owner, name in parts["vectors"]:
        p = getattr(owner, name)
        p.data = p.data[..., perm]


@torch.no_grad()
def rotate_vit(model: VLA, gen: torch.Generator, permutation: bool = False) -> dict:
    """Each tower's residual stream rotated by a random orthogonal map fixing 1 (the towers' final LayerNorm
    affines and the rotation undone in the projector), or (``permutation``) permuted."""
    towers = vit_towers(model.vision)
    blocks, offsets = [], []
    for vit in towers:
        d = _vit_parts(vit)["final"].weight.shape[0]
        if permutation:
            perm = torch.randperm(d, generator=gen)
            permute_vit_tower(vit, perm)
            blocks.append(torch.eye(d, dtype=torch.float64)[perm])
            offsets.append(torch.zeros(d, dtype=torch.float64))
            continue
        q = random_rotation(d, gen)
        gain, bias = transform_vit(vit, q)
        # old output y = gain * n + bias, new output q n  =>  new = q diag(1 / gain) (y - bias)
        a = q @ torch.diag(1.0 / gain)
        blocks.append(a)
        offsets.append(-(a @ bias))
    a = torch.block_diag(*blocks)
    c = torch.cat(offsets)
    reparam_output(model, a, c, torch.linalg.inv(a))
    return {"towers": len(towers), "output_channels": int(a.shape[0])}


@torch.no_grad()
def _dup_linear(lin: nn.Linear, rows: torch.Tensor, cols: torch.Tensor | None, split: torch.Tensor | None) -> nn.Linear:
    """A linear layer whose output j copies old output rows[j] and whose input i reads old input cols[i] with weight
    split[i] (the copies of one old input share its weight)."""
    w = lin.weight.data[rows]
    if cols is not None:
        w = w[:, cols] * split.to(w.dtype)[None]
    new = nn.Linear(w.shape[1], w.shape[0], bias=lin.bias is not None).to(w.dtype)
    new.weight.data.copy_(w)
    if lin.bias is not None:
        new.bias.data.copy_(lin.bias.data[rows])
    return new


def _split(n: int, gen: torch.Generator) -> torch.Tensor:
    """Weights for two copies of n inputs (first block, then second): f and 1 - f, f in [0.1, 0.9]."""
    f = torch.rand(n, generator=gen) * 0.8 + 0.1
    return torch.cat([f, 1 - f])


@torch.no_grad()
def widen_vit_tower(vit: nn.Module, gen: torch.Generator, heads: int) -> None:
    """The residual stream doubled: channel c and c + d hold the same value (LayerNorm's mean and variance over the
    doubled stream are the old ones), every attention head and MLP unit duplicated, readers splitting their weight
    between the copies; the final LayerNorm gives the second block a random affine (dummies)."""
    parts = _vit_parts(vit)
    d = parts["final"].weight.shape[0]
    hd = d // heads
    res = torch.arange(2 * d) % d  # residual channel -> old channel
    # attention channels: new head j (of 2 heads) copies old head j % heads
    att = torch.cat([torch.arange(hd) + (j % heads) * hd for j in range(2 * heads)])
    enc = vit.encoder.layers if hasattr(vit.encoder, "layers") else vit.encoder.layer
    for layer, (ln1, qkv, out, ls1, ln2, fc1, fc2, ls2) in zip(enc, parts["layers"]):
        inter = fc1.weight.shape[0]
        unit = torch.arange(2 * inter) % inter
        att_mod = layer.self_attn if hasattr(layer, "self_attn") else layer.attention
        for name in ("q_proj", "k_proj", "v_proj"):
            setattr(att_mod, name, _dup_linear(getattr(att_mod, name), att, res, _split(d, gen)))
        out_name = "out_proj" if hasattr(att_mod, "out_proj") else "o_proj"
        setattr(att_mod, out_name, _dup_linear(out, res, att, torch.full((2 * d,), 0.5)))
        for attr in ("num_heads", "num_attention_heads"):
            if hasattr(att_mod, attr):
                setattr(att_mod, attr, 2 * heads)
        for attr in ("embed_dim", "all_head_size"):
            if hasattr(att_mod, attr):
                setattr(att_mod, attr, 2 * d)
        layer.mlp.fc1 = _dup_linear(fc1, unit, res, _split(d, gen))
        layer.mlp.fc2 = _dup_linear(fc2, res, unit, _split(inter, gen))
        for ln in (ln1, ln2):
            _dup_norm(ln, res)
        for ls in (ls1, ls2):
            if ls is not None:
                ls.lambda1 = nn.Parameter(ls.lambda1.data[res])
    conv = parts["conv"]
    new = nn.Conv2d(conv.in_channels, 2 * d, conv.kernel_size, conv.stride, conv.padding).to(conv.weight.dtype)
    new.weight.data.copy_(conv.weight.data[res])
    new.bias.data.copy_(conv.bias.data[res])
    emb = vit.embeddings
    if hasattr(emb, "patch_embedding"):
        emb.patch_embedding = new
        pe = emb.position_embedding
        emb.position_embedding = nn.Embedding(pe.num_embeddings, 2 * d).to(pe.weight.dtype)
        emb.position_embedding.weight.data.copy_(pe.weight.data[:, res])
        emb.embed_dim = 2 * d
    else:
        emb.patch_embeddings.projection = new
        for name in ("cls_token", "mask_token", "position_embeddings"):
            setattr(emb, name, nn.Parameter(getattr(emb, name).data[..., res]))
    final = parts["final"]
    _dup_norm(final, res)
    dummy = torch.arange(2 * d) >= d
    sign = torch.where(torch.rand(d, generator=gen) < 0.5, -1.0, 1.0)
    final.weight.data[dummy] = (final.weight.data[:d] * sign * (0.5 + torch.rand(d, generator=gen))).to(final.weight.dtype)
    final.bias.data[dummy] = (torch.randn(d, generator=gen) * 0.5).to(final.bias.dtype)


def _dup_norm(ln: nn.LayerNorm, res: torch.Tensor) -> None:
    ln.weight = nn.Parameter(ln.weight.data[res])
    ln.bias = nn.Parameter(ln.bias.data[res])
    ln.normalized_shape = (len(res),)


@torch.no_grad()
def widen_vit(model: VLA, gen: torch.Generator) -> dict:
    """Every tower's residual stream doubled with dummies at the output (widen_vit_tower), each then permuted; the
    projector reads the real channels only."""
    towers = vit_towers(model.vision)
    d = model.cfg.vision_width
    heads = max(1, d // 64)
    if (2 * d) // 64 != 2 * heads or d % heads:
        raise GuardVLAError(f"a ViT of width {d} cannot be widened with its heads duplicated (a config of twice the "
                            "width has another head count): widen needs a width that is a multiple of 64")
    blocks = []
    for vit in towers:
        widen_vit_tower(vit, gen, heads)
        perm = torch.randperm(2 * d, generator=gen)
        permute_vit_tower(vit, perm)
        inv = torch.empty_like(perm)
        inv[perm] = torch.arange(2 * d)
        a = torch.zeros(2 * d, d, dtype=torch.float64)  # new output = A y on the real channels
        a[inv[:d], torch.arange(d)] = 1.0
        blocks.append(a)
    a = torch.block_diag(*blocks)
    e = model.vision.view_embed.data.double()
    e_new = e @ a.T
    real = a.sum(1) > 0
    e_new[..., ~real] = torch.randn(e.shape[0], 1, int((~real).sum()), generator=gen, dtype=torch.float64) * e.std()
    reparam_output(model, a, torch.zeros(a.shape[0], dtype=torch.float64), a.T)
    model.vision.view_embed = nn.Parameter(e_new.to(model.vision.view_embed.dtype))
    return {"towers": len(towers), "output_channels": int(a.shape[0]), "dummy_channels": int((~real).sum())}
