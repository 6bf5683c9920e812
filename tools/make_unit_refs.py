#!/usr/bin/env python3
"""Parity reference data for the Rust (burn) port of the UniT action tokenizer.

Everything is computed by the OFFICIAL PyTorch implementation (xpeng-robotics/UniT, commit
f1fac18), imported unmodified from ``--unit-repo``; this script only patches from the outside:

* ``transformers.Dinov2Model.from_pretrained`` is replaced (for the duration of the tokenizer
  constructor only) by "build a ``Dinov2Model`` with random weights from a local
  ``Dinov2Config``" -- the official constructor calls ``Dinov2Model.from_pretrained(dinov2_path)``
  (gr00t_n1_tokenizer_unit_inference.py:157, gr00t_n1_tokenizer_unit.py:228), which would
  download facebook/dinov2-large.  Nothing is downloaded (HF_HUB_OFFLINE=1 is set, too).
* missing optional dependencies are stubbed through ``sys.modules`` (see ``install_stubs``).

Run from the repository root (torch 2.5.1 CPU, transformers 4.51.3, safetensors, numpy):

    .venv/bin/python tools/make_unit_refs.py --unit-repo /path/to/UniT

Writes
    model/tests/data/unit_tiny/config.json          tiny config, official config.json format
    model/tests/data/unit_tiny/dinov2/config.json   the tiny DINOv2 (HF Dinov2Config), = dinov2_path
    model/tests/data/unit_tiny/model.safetensors    full official state_dict (f32, official key names)
    model/tests/data/unit_tiny_refs.safetensors     inputs + reference outputs
    model/tests/data/README.md                      description, noise floors, spec discrepancies

The script is deterministic (single thread, fixed seeds, metadata-free/one-key safetensors),
running it twice gives byte-identical files.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import hashlib
import importlib
import importlib.machinery
import json
import os
import re
import sys
import types
from collections import OrderedDict
from pathlib import Path

# No network, ever.  (Must be set before transformers / huggingface_hub are imported.)
os.environ["HF_HUB_OFFLINE"] = "1"
os.environ["TRANSFORMERS_OFFLINE"] = "1"
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
DATA_DIR = REPO_ROOT / "model" / "tests" / "data"
CKPT_DIR = DATA_DIR / "unit_tiny"
REFS_PATH = DATA_DIR / "unit_tiny_refs.safetensors"
README_PATH = DATA_DIR / "README.md"

OFFICIAL_JSON = "gr00t/model/configs/shared_tokenizer/gr00t_tokenizer_mix_unified_eef_dino.json"

B = 4
EMBODIMENT_IDS = [0, 1, 3, 2]
ACTION_WIDTHS = [29, 8, 5, 57]   # valid action dims per row (rest is zero padding, mask false)
STATE_WIDTHS = [58, 8, 10, 57]   # valid state dims per row (rest is zero padding)
PV = [1, 0, 1, 1]
PA = [1, 1, 0, 1]
IMG = 56                          # 56 / 14 = 4 -> 16 patches
INPUT_SEED = 1234
MIN_GAP_WANTED = 1e-2             # seed search: best-vs-second-best VQ distance gap wanted
MIN_DISTINCT_CODES = 5            # per stage, on the main batch


# ---------------------------------------------------------------------------------------------
# stubs for optional dependencies / package __init__ side effects
# ---------------------------------------------------------------------------------------------
def _map_structure(fn, *structs):
    """Minimal stand-in for dm-tree's ``tree.map_structure`` (only the cases used by
    ``GR00T_Tokenizer.prepare_input``: tensors, None, and (nested) mappings such as
    ``BatchFeature``)."""
    s0 = structs[0]
    if isinstance(s0, dict) or hasattr(s0, "keys") and hasattr(s0, "__getitem__"):
        out = {k: _map_structure(fn, *[s[k] for s in structs]) for k in s0.keys()}
        try:
            return type(s0)(out)
        except Exception:  # pragma: no cover
            return out
    if isinstance(s0, (list, tuple)):
        return type(s0)(_map_structure(fn, *xs) for xs in zip(*structs))
    return fn(*structs)


def install_stubs(unit_repo: Path) -> list[str]:
    notes = []
    # import the transformers pieces first, so that their optional-dependency probes never see a stub
    import transformers.modeling_utils  # noqa: F401
    import transformers.models.vit.modeling_vit  # noqa: F401
    import transformers.models.dinov2.modeling_dinov2  # noqa: F401
    # 1. dm-tree (`import tree`, gr00t_n1_tokenizer_unit{,_inference}.py:21) is only used for
    #    tree.map_structure(to_device_with_maybe_dtype, ...) in prepare_input.  It is a compiled
    #    package we do not need: stub it with an equivalent pure-python map_structure.
    try:
        import tree  # noqa: F401
    except ImportError:
        m = types.ModuleType("tree")
        m.map_structure = _map_structure
        m.__spec__ = importlib.machinery.ModuleSpec("tree", None)
        sys.modules["tree"] = m
        notes.append("`tree` (dm-tree) stubbed with a pure-python map_structure")
    # 2. einops (`from einops import rearrange`, tokenizer/vector_quantizer.py:31) is only used by
    #    the non-default VQ variants (ema/fsq); the default ResidualVectorQuantizer never calls it.
    try:
        import einops  # noqa: F401
    except ImportError:
        m = types.ModuleType("einops")

        def _rearrange(*a, **k):  # pragma: no cover
            raise RuntimeError("einops.rearrange stub called (non-default VQ path)")

        m.rearrange = _rearrange
        m.__spec__ = importlib.machinery.ModuleSpec("einops", None)
        sys.modules["einops"] = m
        notes.append("`einops` stubbed (rearrange is only used by the unused ema/fsq VQ variants)")
    # 3. `gr00t/model/__init__.py` imports GR00T_N1_5 and the policy (Eagle/Qwen backbone,
    #    diffusers, ...).  The tokenizer modules need none of it.  Register `gr00t` and
    #    `gr00t.model` as bare packages pointing at the repo folders so that importing
    #    `gr00t.model.tokenizer.*` / `gr00t.model.gr00t_n1_tokenizer_unit*` does not execute
    #    that __init__.  (`gr00t/` and `gr00t/model/tokenizer/` have no __init__.py at all.)
    for name, sub in (("gr00t", "gr00t"), ("gr00t.model", "gr00t/model")):
        pkg = types.ModuleType(name)
        pkg.__path__ = [str(unit_repo / sub)]
        pkg.__package__ = name
        sys.modules[name] = pkg
    notes.append("`gr00t` and `gr00t.model` registered as bare packages (skips gr00t/model/__init__.py, "
                 "which imports the VLA policy and its heavy deps)")
    return notes


# ---------------------------------------------------------------------------------------------
# tiny config (official JSON, values replaced)
# ---------------------------------------------------------------------------------------------
H = 32
Q = 4
A = 128
S = 128
T = 16
E = 4
D_VQ = 8
N_E = 16
DINO_LAYERS = 3


def tiny_dinov2_config_dict() -> dict:
    # DINOv2 hidden MUST equal the tokenizer hidden_size: VisionBranchEncoder reshapes the DINOv2
    # patch features to (B, -1, hidden_size) without a check (vision_branch_encoder.py:121-122)
    # and the vision M-Former's input_hidden_size is overwritten with hidden_size
    # (vision_branch_encoder.py:76); the vision decoder projects the same features with
    # Linear(hidden, hidden) and compares its output with them (modeling_lmd_vit.py:21,
    # gr00t_n1_tokenizer_unit.py:626).  So the brief's "DINOv2 hidden 48" is forced to 32.
    # Intermediate 96 is kept via mlp_ratio 3 (Dinov2Config has no intermediate_size).
    return dict(
        model_type="dinov2",
        hidden_size=H,
        num_hidden_layers=DINO_LAYERS,
        num_attention_heads=4,
        mlp_ratio=3,
        hidden_act="gelu",
        hidden_dropout_prob=0.0,
        attention_probs_dropout_prob=0.0,
        initializer_range=0.02,
        layer_norm_eps=1e-6,
        image_size=IMG,
        patch_size=14,
        num_channels=3,
        qkv_bias=True,
        layerscale_value=1.0,
        drop_path_rate=0.0,
        use_swiglu_ffn=False,
        apply_layernorm=True,
        reshape_hidden_states=True,
        use_mask_token=True,
    )


def tiny_config_dict(unit_repo: Path) -> dict:
    """Start from the official JSON so that every key / the nesting is the official one."""
    cfg = json.loads((unit_repo / OFFICIAL_JSON).read_text(), object_pairs_hook=OrderedDict)
    cfg["torch_dtype"] = "float32"
    cfg["action_horizon"] = T
    cfg["action_dim"] = A
    cfg["state_dim"] = S
    cfg["query_num"] = Q
    cfg["hidden_size"] = H
    bb = cfg["backbone_cfg"]
    # resolved relative to the folder holding this config.json (see README); a HF-style folder
    # with the tiny Dinov2Config.  The official constructor passes it to Dinov2Model.from_pretrained.
    bb["dinov2_path"] = "dinov2"
    bb["dinov2_layer_index"] = -2
    vb = cfg["vision_branch_cfg"]
    vb["hidden_size"] = H
    vb["query_num"] = Q
    vb["m_former_cfg"].update(hidden_size=H, num_hidden_layers=2, num_attention_heads=4,
                              intermediate_size=64, hidden_dropout_prob=0.0,
                              attention_probs_dropout_prob=0.0, query_num=Q,
                              input_hidden_size=H,  # ignored by the code (overwritten with hidden_size)
                              max_seq_len=64)
    ae = cfg["action_encoder_cfg"]
    ae.update(action_dim=A, state_dim=S, action_horizon=T, hidden_size=H, query_num=Q,
              max_num_embodiments=E, num_conv_layers=3, conv_kernel_size=5, conv_stride=2,
              use_dilation=True, dropout=0.0, downsample_target_len=None)
    ae["m_former_cfg"].update(hidden_size=H, num_hidden_layers=2, num_attention_heads=4,
                              intermediate_size=64, hidden_dropout_prob=0.0,
                              attention_probs_dropout_prob=0.0, query_num=Q, input_hidden_size=H)
    # fusion WITHOUT m_former_cfg (as the official JSON): the default derivation path
    # (layers = num_layers, heads = max(1, H//64) = 1 here, intermediate 4H = 128, dropout 0.1)
    # is exercised; num_attention_heads / dropout / hidden_size / query_num are NOT read.
    cfg["fusion_cfg"] = OrderedDict(hidden_size=H, query_num=Q, num_layers=2,
                                    num_attention_heads=4, dropout=0.0)
    vq = cfg["vq_cfg"]
    vq.update(n_e=N_E, e_dim=D_VQ, beta=0.25, sane_index_shape=False, num_stages=2)
    vq["stages"] = [OrderedDict(n_e=N_E, e_dim=D_VQ, beta=0.5), OrderedDict(n_e=N_E, e_dim=D_VQ, beta=0.1)]
    vd = cfg["vision_decoder_cfg"]
    # vision decoder hidden must equal H too: query_pooling_layer = Linear(query_num*hidden, hidden)
    # applied to quantized_up.reshape(B,1,Q*H) (modeling_lmd_vit.py:28,45-48).
    vd.update(hidden_size=H, num_hidden_layers=2, num_attention_heads=4, intermediate_size=64,
              hidden_dropout_prob=0.0, attention_probs_dropout_prob=0.0, image_size=IMG,
              patch_size=14, encoder_stride=14, num_patches=16, num_channels=3, query_num=Q,
              input_hidden_size=H, latent_motion_dim=H, is_io_hidden_states=True)
    ad = cfg["action_decoder_cfg"]
    ad.update(action_dim=A, action_horizon=T, hidden_size=H, query_num=Q, num_conv_layers=3,
              conv_kernel_size=5, upsample_stride=2, use_dilation=False, max_num_embodiments=E,
              dropout=0.0)
    ad["m_former_cfg"].update(hidden_size=H, num_hidden_layers=2, num_attention_heads=4,
                              intermediate_size=64, hidden_dropout_prob=0.0,
                              attention_probs_dropout_prob=0.0, query_num=Q, input_hidden_size=H)
    # distinct weights so that a port that mixes them up is caught (official: 1 / 1 / 1 / 0)
    cfg["reconstruction_loss_weights"] = OrderedDict(vision=1.0, action=0.5, vq_commitment=0.25, lpips=0.0)
    cfg["use_lpips_loss"] = False
    cfg["bridge_projector_mid_dim"] = H
    cfg["_comment_parity"] = ("Tiny random-weight parity config written by tools/make_unit_refs.py; "
                              "backbone_cfg.dinov2_path is relative to this folder.")
    return cfg


# ---------------------------------------------------------------------------------------------
# building the official model
# ---------------------------------------------------------------------------------------------
@contextlib.contextmanager
def local_dinov2(base_dir: Path):
    """Make ``Dinov2Model.from_pretrained(path)`` build a random-weight model from
    ``<path>/config.json`` (path relative to ``base_dir``) instead of downloading."""
    from transformers import Dinov2Config, Dinov2Model

    had_own = "from_pretrained" in Dinov2Model.__dict__
    orig = Dinov2Model.__dict__.get("from_pretrained")

    def fake_from_pretrained(cls, path, *args, **kwargs):
        p = Path(path)
        if not p.is_absolute():
            p = base_dir / p
        if not (p / "config.json").is_file():
            raise FileNotFoundError(f"tiny DINOv2 config not found at {p} (refusing to download)")
        cfg = Dinov2Config.from_pretrained(str(p))
        return cls(cfg)

    Dinov2Model.from_pretrained = classmethod(fake_from_pretrained)
    try:
        yield
    finally:
        if had_own:
            Dinov2Model.from_pretrained = orig
        else:
            del Dinov2Model.from_pretrained  # back to the inherited PreTrainedModel.from_pretrained


def build(cls, cfg_cls, cfg_dict: dict, seed: int):
    torch.manual_seed(seed)
    cfg = cfg_cls(**copy.deepcopy(cfg_dict))
    with local_dinov2(CKPT_DIR), contextlib.redirect_stdout(sys.stderr):
        model = cls(cfg)
    return model


def _normal(gen, shape, std=1.0, mean=0.0):
    return torch.randn(shape, generator=gen, dtype=torch.float32) * std + mean


def reinit_(model: nn.Module, gen: torch.Generator):
    """Re-initialise EVERY parameter (deterministic order = named_parameters order)."""
    from gr00t.model.tokenizer.action_branch_encoder import (
        CategorySpecificCausalConv1D, CategorySpecificLayerNorm, CategorySpecificLinear)
    from gr00t.model.tokenizer.m_former import MFormerEmbeddings
    from gr00t.model.tokenizer.modeling_lmd_vit import LMDViTEmbeddings
    from transformers.models.dinov2.modeling_dinov2 import Dinov2Embeddings, Dinov2LayerScale

    owner = {}
    for mname, mod in model.named_modules():
        for pname, _ in mod.named_parameters(recurse=False):
            owner[f"{mname}.{pname}" if mname else pname] = (mod, pname)
    done = set()
    with torch.no_grad():
        for name, p in model.named_parameters():
            mod, pname = owner[name]
            shp = tuple(p.shape)
            if isinstance(mod, (nn.LayerNorm, CategorySpecificLayerNorm)):
                new = _normal(gen, shp, 0.1, 1.0) if pname == "weight" else _normal(gen, shp, 0.1)
            elif isinstance(mod, Dinov2LayerScale):
                new = _normal(gen, shp, 0.2, 1.0)
            elif isinstance(mod, (nn.Linear, nn.Conv2d)):
                if pname == "weight":
                    fan_in = int(np.prod(shp[1:]))
                    new = _normal(gen, shp, 1.0 / np.sqrt(fan_in))
                else:
                    new = _normal(gen, shp, 0.1)
            elif isinstance(mod, CategorySpecificCausalConv1D):
                # W [E, C_out, C_in, k]
                new = _normal(gen, shp, 1.0 / np.sqrt(shp[2] * shp[3])) if pname == "W" else _normal(gen, shp, 0.1)
            elif isinstance(mod, CategorySpecificLinear):
                # W [E, C_in, C_out] (in-major)
                new = _normal(gen, shp, 1.0 / np.sqrt(shp[1])) if pname == "W" else _normal(gen, shp, 0.1)
            elif isinstance(mod, MFormerEmbeddings):
                std = {"latent_motion_token": 0.5, "sep_token": 0.5, "position_embeddings": 0.2,
                       "token_type_embeddings": 0.5}[pname]
                new = _normal(gen, shp, std)  # the two token-type rows are independent draws
            elif isinstance(mod, LMDViTEmbeddings):
                assert pname == "position_embeddings"
                new = _normal(gen, shp, 0.2)
            elif isinstance(mod, Dinov2Embeddings):
                std = {"cls_token": 0.5, "mask_token": 0.5, "position_embeddings": 0.2}[pname]
                new = _normal(gen, shp, std)
            elif isinstance(mod, nn.Embedding):
                new = _normal(gen, shp, 1.0)  # VQ codebooks: replaced data-dependently later
            elif name == "pos_embed":
                new = _normal(gen, shp, 0.2)
            else:
                raise RuntimeError(f"parameter not covered by reinit: {name} ({type(mod).__name__})")
            p.copy_(new)
            done.add(name)
    assert done == set(n for n, _ in model.named_parameters())


def set_dropout_zero(model: nn.Module) -> int:
    """Dropout off in train mode: every nn.Dropout p=0 and every HF attention module's
    ``dropout_prob`` (used as the SDPA/eager attention-prob dropout in training) = 0."""
    n = 0
    for m in model.modules():
        if isinstance(m, nn.Dropout):
            m.p = 0.0
            n += 1
        if hasattr(m, "dropout_prob"):
            m.dropout_prob = 0.0
            n += 1
        if type(m).__name__ == "Dinov2DropPath":
            m.drop_prob = 0.0
    return n


# ---------------------------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------------------------
def make_inputs() -> dict:
    g = torch.Generator().manual_seed(INPUT_SEED)
    actions = torch.randn(B, T, A, generator=g)
    mask = torch.zeros(B, T, A, dtype=torch.bool)
    state = torch.randn(B, 1, S, generator=g)
    for i in range(B):
        actions[i, :, ACTION_WIDTHS[i]:] = 0.0
        mask[i, :, :ACTION_WIDTHS[i]] = True
        state[i, :, STATE_WIDTHS[i]:] = 0.0
    obs = torch.randn(B, 1, 3, IMG, IMG, generator=g)
    goal = torch.randn(B, 1, 3, IMG, IMG, generator=g)
    interp42 = torch.randn(B, 3, 42, 42, generator=g)
    interp70 = torch.randn(B, 3, 70, 70, generator=g)
    return OrderedDict(
        actions=actions, action_mask=mask, state=state,
        embodiment_id=torch.tensor(EMBODIMENT_IDS, dtype=torch.int64),
        imagenet_obs_images=obs, imagenet_goal_images=goal,
        pv=torch.tensor(PV, dtype=torch.int64), pa=torch.tensor(PA, dtype=torch.int64),
        interp42=interp42, interp70=interp70,
    )


def batch_dict(inp: dict, pv=None, pa=None, dtype=torch.float32) -> dict:
    """The batch dict the official forward expects (keys as delivered by the data pipeline)."""
    d = {
        "action": inp["actions"].to(dtype).clone(),
        "action_mask": inp["action_mask"].clone(),
        "state": inp["state"].to(dtype).clone(),
        "embodiment_id": inp["embodiment_id"].clone(),
        "imagenet_obs_images": inp["imagenet_obs_images"].to(dtype).clone(),
        "imagenet_goal_images": inp["imagenet_goal_images"].to(dtype).clone(),
    }
    if pv is not None:
        d["pv"] = pv.clone()
    if pa is not None:
        d["pa"] = pa.clone()
    return d


# ---------------------------------------------------------------------------------------------
# hooks
# ---------------------------------------------------------------------------------------------
class Recorder:
    def __init__(self, model, names):
        self.rec = {n: [] for n in names}
        self.pre = {}
        self.handles = []
        mods = dict(model.named_modules())
        for n in names:
            self.handles.append(mods[n].register_forward_hook(self._hook(n)))
        for i, layer in enumerate(model.vq.layers):
            key = f"vq.layers.{i}"
            self.pre[key] = []
            self.handles.append(layer.register_forward_pre_hook(self._pre(key)))

    def _hook(self, n):
        def f(mod, args, out):
            self.rec[n].append(_detach(out))
        return f

    def _pre(self, n):
        def f(mod, args):
            self.pre[n].append(args[0].detach().clone())
        return f

    def close(self):
        for h in self.handles:
            h.remove()


def _detach(x):
    if torch.is_tensor(x):
        return x.detach().clone()
    if isinstance(x, (tuple, list)):
        return type(x)(_detach(v) for v in x)
    if hasattr(x, "keys"):
        return {k: _detach(x[k]) for k in x.keys()}
    if hasattr(x, "last_hidden_state"):
        return x.last_hidden_state.detach().clone()
    return x


HOOKED = [
    "vision_branch.vision_model", "vision_branch", "action_branch.action_conv_encoder",
    "action_branch.state_encoder", "action_branch", "fusion", "fusion.shared_projection",
    "vq_down_resampler", "vq", "bridge_projector", "vision_decoder",
    "action_decoder.resnet_decoder", "action_decoder",
]


# ---------------------------------------------------------------------------------------------
# forward passes
# ---------------------------------------------------------------------------------------------
@torch.no_grad()
def manual_chain(model, inp, pv, pa, dtype):
    """The official forward, re-done by calling the official submodules in sequence."""
    Hh, Qq = model.hidden_size, model.query_num
    obs = inp["imagenet_obs_images"].to(dtype).squeeze(1)
    goal = inp["imagenet_goal_images"].to(dtype).squeeze(1)
    ids = inp["embodiment_id"]
    act = inp["actions"].to(dtype)
    st = inp["state"].to(dtype)
    vb = model.vision_branch
    r = OrderedDict()
    r["obs_feats"] = vb.vision_model(obs).reshape(B, -1, Hh)
    r["goal_feats"] = vb.vision_model(goal).reshape(B, -1, Hh)
    r["visual_tokens"] = vb.m_former(cond_hidden_states=r["obs_feats"],
                                     target_hidden_states=r["goal_feats"]).last_hidden_state[:, :Qq]
    ab = model.action_branch
    r["action_features"] = ab.action_conv_encoder(act, ids)
    r["state_features"] = ab.state_encoder(st, ids)
    r["action_tokens"] = ab.m_former(cond_hidden_states=r["state_features"],
                                     target_hidden_states=r["action_features"]).last_hidden_state[:, :Qq]
    fu = model.fusion
    vt, at = r["visual_tokens"], r["action_tokens"]
    r["fusion_mformer_queries"] = fu.m_former(cond_hidden_states=vt, target_hidden_states=at).last_hidden_state[:, :Qq]
    r["fusion_visual_path"] = fu.shared_projection(fu.align_visual(vt))
    r["fusion_action_path"] = fu.shared_projection(fu.align_action(at))
    r["fusion_fused_path"] = fu.shared_projection(fu.align_fused(r["fusion_mformer_queries"]))
    r["unit_tokens"] = fu(visual_tokens=vt, action_tokens=at, pv=pv, pa=pa)
    r["before_quant"] = model.vq_down_resampler(r["unit_tokens"])
    r["quantized"], r["indices"], r["vq_loss"] = model.vq(r["before_quant"])
    r["quantized_up"] = model.bridge_projector(r["quantized"])
    r["goal_embeds"] = r["quantized_up"] + model.pos_embed.unsqueeze(0)
    r["vision_pred"] = model.vision_decoder(cond_input=r["obs_feats"], latent_motion_tokens=r["quantized_up"])
    r["action_decoder_mformer_queries"] = model.action_decoder.m_former(
        cond_hidden_states=r["state_features"], target_hidden_states=r["goal_embeds"]).last_hidden_state[:, :Qq]
    r["action_pred"] = model.action_decoder._decode_internal(r["goal_embeds"], r["state_features"], ids)
    return r


def vq_gaps(model, stage_inputs):
    """exact (float64) best-vs-second-best distance gap of each VQ decision, per stage."""
    out = []
    for i, z in enumerate(stage_inputs):
        cb = model.vq.layers[i].embedding.weight.detach().double()
        d = torch.cdist(z.reshape(-1, z.shape[-1]).double(), cb, compute_mode="donot_use_mm_for_euclid_dist")
        s = torch.sort(d, dim=1).values
        out.append((s[:, 1] - s[:, 0]).min().item())
    return out


@torch.no_grad()
def run_official(model, inp, dtype, entry_model=None):
    """All official-code computations for one model (f32 or f64)."""
    res = OrderedDict()
    pv, pa = inp["pv"], inp["pa"]
    model.eval()
    # ---- 1. main batch, eval, losses (official forward, action_mode=False), hooks on ----
    rec = Recorder(model, HOOKED)
    out = model(batch_dict(inp, pv, pa, dtype))
    rec.close()
    R = rec.rec
    vis_calls = R["vision_branch.vision_model"]
    vt, of, gf = R["vision_branch"][0]
    at, sf = R["action_branch"][0]
    q, idx, vql = R["vq"][0]
    res["out.obs_feats"] = vis_calls[0]
    res["out.goal_feats"] = vis_calls[1]
    res["out.visual_tokens"] = vt
    res["out.action_features"] = R["action_branch.action_conv_encoder"][0]
    res["out.state_features"] = sf
    res["out.action_tokens"] = at
    sp = R["fusion.shared_projection"]  # called in the order visual, action, fused
    res["dbg.fusion_visual_path"], res["dbg.fusion_action_path"], res["dbg.fusion_fused_path"] = sp
    res["out.unit_tokens"] = R["fusion"][0]
    res["out.before_quant"] = R["vq_down_resampler"][0]
    res["out.quantized"] = q
    res["out.indices"] = idx
    res["dbg.vq_stage1_input"] = rec.pre["vq.layers.1"][0]
    res["out.quantized_up"] = R["bridge_projector"][0]
    res["out.goal_embeds"] = res["out.quantized_up"] + model.pos_embed.detach().unsqueeze(0)
    res["out.vision_pred"] = R["vision_decoder"][0]
    res["out.action_pred"] = R["action_decoder.resnet_decoder"][0]
    res["loss.vision"] = out["vision_cos_loss"].reshape(1)
    assert torch.equal(out["vision_cos_loss"], out["vision_recon_loss"])
    res["loss.vision_cos_sim"] = out["vision_cos_sim"].reshape(1)
    res["loss.action"] = out["action_recon_loss"].reshape(1)
    res["loss.vq"] = out["vq_loss"].reshape(1)
    res["loss.total"] = out["loss"].reshape(1)
    cos = F.cosine_similarity(res["out.vision_pred"], res["out.goal_feats"], dim=-1)
    res["loss.vision_per_sample"] = 1 - cos.mean(dim=-1)
    res["loss.action_per_sample"] = R["action_decoder"][0]["per_sample_loss"]
    assert torch.allclose(res["loss.vision_per_sample"].mean(), out["vision_cos_loss"], rtol=0, atol=1e-6)
    stage_inputs_main = [rec.pre["vq.layers.0"][0], rec.pre["vq.layers.1"][0]]
    res["dbg.vq_dist0"] = torch.cdist(stage_inputs_main[0].reshape(-1, D_VQ), model.vq.layers[0].embedding.weight)
    res["dbg.vq_dist1"] = torch.cdist(stage_inputs_main[1].reshape(-1, D_VQ), model.vq.layers[1].embedding.weight)
    # DINOv2 intermediate hidden states (obs frame) incl. CLS, and the layer selection check
    hs = model.vision_branch.vision_model.model(batch_dict(inp, dtype=dtype)["imagenet_obs_images"].squeeze(1),
                                                output_hidden_states=True)
    res["dbg.dino_obs_hidden_states"] = torch.stack(hs.hidden_states, 0)
    res["dbg.dino_obs_last_hidden_state"] = hs.last_hidden_state
    assert len(hs.hidden_states) == DINO_LAYERS + 1
    assert torch.equal(hs.hidden_states[-2][:, 1:], res["out.obs_feats"])

    # ---- 2. the same by calling the submodules in sequence (must agree bit-for-bit) ----
    man = manual_chain(model, inp, pv, pa, dtype)
    chk = {"obs_feats": "out.obs_feats", "goal_feats": "out.goal_feats", "visual_tokens": "out.visual_tokens",
           "action_features": "out.action_features", "state_features": "out.state_features",
           "action_tokens": "out.action_tokens", "fusion_visual_path": "dbg.fusion_visual_path",
           "fusion_action_path": "dbg.fusion_action_path", "fusion_fused_path": "dbg.fusion_fused_path",
           "unit_tokens": "out.unit_tokens", "before_quant": "out.before_quant", "quantized": "out.quantized",
           "indices": "out.indices", "quantized_up": "out.quantized_up", "goal_embeds": "out.goal_embeds",
           "vision_pred": "out.vision_pred", "action_pred": "out.action_pred"}
    manual_max = 0.0
    for k, rk in chk.items():
        a, b = man[k], res[rk]
        if a.dtype == torch.int64:
            assert torch.equal(a, b), k
        else:
            manual_max = max(manual_max, (a - b).abs().max().item())
    assert torch.equal(man["vq_loss"].reshape(1), res["loss.vq"])
    res["dbg.fusion_mformer_queries"] = man["fusion_mformer_queries"]
    res["dbg.action_decoder_mformer_queries"] = man["action_decoder_mformer_queries"]

    # ---- 3. official get_action (action_mode=True) returns action_pred directly ----
    ga = model.get_action(batch_dict(inp, pv, pa, dtype))
    assert torch.equal(ga["action_pred"], res["out.action_pred"])
    assert torch.equal(ga["vq_indices"], res["out.indices"])

    # ---- 4. inference entry, return_motion_token_ids_only=True ----
    em = entry_model if entry_model is not None else model
    em.eval()
    e = em(batch_dict(inp, pv, pa, dtype), return_motion_token_ids_only=True)
    assert torch.equal(e["before_quant"], res["out.before_quant"])
    assert torch.equal(e["indices"], res["out.indices"])
    assert torch.equal(e["quant"], res["out.quantized"])
    zeros, ones = torch.zeros(B, dtype=torch.int64), torch.ones(B, dtype=torch.int64)
    rec = Recorder(em, ["fusion"])
    e = em(batch_dict(inp, zeros, ones, dtype), return_motion_token_ids_only=True)  # action-only route
    rec.close()
    res["act.before_quant"], res["act.quant"], res["act.indices"] = e["before_quant"], e["quant"], e["indices"]
    res["act.unit_tokens"] = rec.rec["fusion"][0]
    stage_inputs_act = [rec.pre["vq.layers.0"][0], rec.pre["vq.layers.1"][0]]
    rec = Recorder(em, ["fusion"])
    e = em(batch_dict(inp, None, None, dtype), return_motion_token_ids_only=True)  # no pv/pa: defaults 1/1
    rec.close()
    res["def.before_quant"], res["def.quant"], res["def.indices"] = e["before_quant"], e["quant"], e["indices"]
    stage_inputs_def = [rec.pre["vq.layers.0"][0], rec.pre["vq.layers.1"][0]]
    rec = Recorder(em, ["fusion"])
    e = em(batch_dict(inp, ones, zeros, dtype), return_motion_token_ids_only=True)  # vision-only route
    rec.close()
    stage_inputs_vis = [rec.pre["vq.layers.0"][0], rec.pre["vq.layers.1"][0]]

    # ---- 5. extra: DINOv2 positional-embedding interpolation (bicubic) ----
    vm = model.vision_branch.vision_model
    for n in ("interp42", "interp70"):
        res[f"extra.dino_{n}_feats"] = vm(inp[n].to(dtype))

    # ---- 6. training-class losses in train mode, dropout off ----
    tm = model  # caller passes the training class as `model`
    was_ms = tm.config.use_multi_scenario_training
    saved_vq = [(l.usage.clone(), l.internal_step.clone()) for l in tm.vq.layers]
    tm.train()
    set_dropout_zero(tm)
    tm.config.use_multi_scenario_training = False
    o1 = tm(batch_dict(inp, pv, pa, dtype))
    tm.config.use_multi_scenario_training = True
    rec = Recorder(tm, ["fusion", "vq_down_resampler", "vq"])
    o3 = tm(batch_dict(inp, pv, pa, dtype))
    rec.close()
    tm.config.use_multi_scenario_training = was_ms
    tm.eval()
    for l, (u, s) in zip(tm.vq.layers, saved_vq):
        l.usage.copy_(u)
        l.internal_step.copy_(s)
    train_single_maxdiff = max((o1[k].reshape(1) - res[r]).abs().max().item()
                               for k, r in (("vision_cos_loss", "loss.vision"), ("action_recon_loss", "loss.action"),
                                            ("vq_loss", "loss.vq"), ("loss", "loss.total")))
    res["ms.pv"] = torch.tensor([1] * B + [1] * B + [0] * B, dtype=torch.int64)
    res["ms.pa"] = torch.tensor([1] * B + [0] * B + [1] * B, dtype=torch.int64)
    res["ms.unit_tokens"] = rec.rec["fusion"][0]
    res["ms.before_quant"] = rec.rec["vq_down_resampler"][0]
    res["ms.indices"] = rec.rec["vq"][0][1]
    res["ms.loss.vision"] = o3["vision_cos_loss"].reshape(1)
    res["ms.loss.vision_cos_sim"] = o3["vision_cos_sim"].reshape(1)
    res["ms.loss.action"] = o3["action_recon_loss"].reshape(1)
    res["ms.loss.vq"] = o3["vq_loss"].reshape(1)
    res["ms.loss.total"] = o3["loss"].reshape(1)
    for sc in ("both", "vision_only", "action_only"):
        res[f"ms.loss.{sc}_vision"] = o3[f"{sc}_vision_cos_loss"].reshape(1)
        res[f"ms.loss.{sc}_action"] = o3[f"{sc}_action_recon_loss"].reshape(1)
    res["ms.vq_active_codes"] = torch.tensor(
        [[int(o3[f"{sc}_vq_active_codes_layer_{l}"]) for l in range(2)]
         for sc in ("both", "vision_only", "action_only")], dtype=torch.int64)
    stage_inputs_ms = [rec.pre["vq.layers.0"][0], rec.pre["vq.layers.1"][0]]
    assert "unit_fusion_distill_loss" not in o3

    info = dict(manual_max=manual_max, train_single_maxdiff=train_single_maxdiff,
                stage_inputs=dict(main=stage_inputs_main, act=stage_inputs_act, default=stage_inputs_def,
                                  vis=stage_inputs_vis, ms=stage_inputs_ms))
    return res, info


@torch.no_grad()
def eval_before_quant_all_routes(model, inp):
    model.eval()
    zs = []
    for pv, pa in ((1, 1), (1, 0), (0, 1)):
        e = model(batch_dict(inp, torch.full((B,), pv), torch.full((B,), pa)), return_motion_token_ids_only=True)
        zs.append(e["before_quant"].reshape(-1, D_VQ))
    return torch.cat(zs, 0)


N_CODEBOOK_DRAWS = 4000


def _best_codebook(z: torch.Tensor, main_rows: torch.Tensor, gen: torch.Generator):
    """Among N_CODEBOOK_DRAWS codebooks ~ N(mean(z), std(z)) pick the one maximising the minimum
    best-vs-second-best distance gap over all rows of z (float64 evaluation), subject to using at
    least MIN_DISTINCT_CODES distinct codes on the main-batch rows."""
    mu, sd = z.mean(0), z.std(0)
    draws = mu + sd * torch.randn(N_CODEBOOK_DRAWS, N_E, D_VQ, generator=gen)
    d = torch.cdist(z.double().unsqueeze(0).expand(N_CODEBOOK_DRAWS, -1, -1), draws.double(),
                    compute_mode="donot_use_mm_for_euclid_dist")           # [N, rows, codes]
    srt = torch.sort(d, dim=-1)
    gap = (srt.values[..., 1] - srt.values[..., 0]).min(dim=-1).values     # [N]
    idx = srt.indices[..., 0][:, main_rows]                                # [N, main rows]
    distinct = torch.tensor([torch.unique(r).numel() for r in idx])
    gap = torch.where(distinct >= MIN_DISTINCT_CODES, gap, torch.full_like(gap, -1.0))
    best = int(torch.argmax(gap))
    return draws[best].clone(), float(gap[best])


@torch.no_grad()
def set_codebooks_(model, inp, gen):
    """Data-dependent codebooks.  z = before_quant of the three routes (fused, vision-only,
    action-only; 3 x B*Q = 48 vectors).  Stage 0: best of N draws ~ N(mean z, std z) (max-min gap),
    stage 1: the same on the stage-0 residual (computed exactly like the official STE: r = z - (z + (e - z)))."""
    z = eval_before_quant_all_routes(model, inp)  # rows: [fused | vision-only | action-only], each B*Q
    # rows used by the main batch (pv/pa per row -> route)
    route_of = {(1, 1): 0, (1, 0): 1, (0, 1): 2}
    main_rows = []
    for i in range(B):
        r = route_of[(PV[i], PA[i])]
        main_rows += [r * B * Q + i * Q + j for j in range(Q)]
    main_rows = torch.tensor(main_rows)
    cb0, _ = _best_codebook(z, main_rows, gen)
    model.vq.layers[0].embedding.weight.copy_(cb0)
    e0 = cb0[torch.cdist(z, cb0).argmin(1)]
    r = z - (z + (e0 - z))
    cb1, _ = _best_codebook(r, main_rows, gen)
    model.vq.layers[1].embedding.weight.copy_(cb1)


# ---------------------------------------------------------------------------------------------
# output helpers
# ---------------------------------------------------------------------------------------------
def save_safetensors_sorted(tensors: dict, path: Path, metadata=None):
    from safetensors.torch import save_file
    t = OrderedDict((k, tensors[k].detach().contiguous().clone()) for k in sorted(tensors))
    save_file(t, str(path), metadata=metadata)


def sha256(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def describe(name: str) -> str:
    D = {
        "in.actions": "normalised padded action chunk; dims >= width_i are 0",
        "in.action_mask": "bool, true on the first width_i dims of every step (widths 29, 8, 5, 57)",
        "in.state": "padded state (state_horizon 1); dims >= state width (58, 8, 10, 57) are 0",
        "in.embodiment_id": "per-row embodiment (row of every per-embodiment tensor)",
        "in.imagenet_obs_images": "obs frame, already ImageNet-normalised (random normal)",
        "in.imagenet_goal_images": "goal frame, already ImageNet-normalised (random normal)",
        "in.pv": "visual presence per row (both / action-only / vision-only / both)",
        "in.pa": "action presence per row",
        "in.dino_interp42_images": "extra DINOv2 input 42x42 (3x3 patches: pos-embed 4x4 -> 3x3 bicubic)",
        "in.dino_interp70_images": "extra DINOv2 input 70x70 (5x5 patches: pos-embed 4x4 -> 5x5 bicubic)",
        "out.obs_feats": "DINOv2 hidden_states[-2] (output of block 2 of 3, before the final LN), CLS dropped",
        "out.goal_feats": "same for the goal frame",
        "out.visual_tokens": "vision M-Former(cond=obs_feats, target=goal_feats) first Q tokens",
        "out.action_features": "action conv ResNet output (stem stride 2 + 2 res blocks + final CSLN), before the M-Former",
        "out.state_features": "per-embodiment state MLP output",
        "out.action_tokens": "action M-Former(cond=state_features, target=action_features) first Q tokens",
        "out.unit_tokens": "fusion output for in.pv / in.pa",
        "out.before_quant": "vq_down_resampler(unit_tokens)",
        "out.quantized": "RVQ output (sum of the two stages' STE outputs)",
        "out.indices": "RVQ indices, last axis = stage",
        "out.quantized_up": "bridge_projector(quantized); vision decoder input (no pos_embed)",
        "out.goal_embeds": "quantized_up + pos_embed; action decoder input",
        "out.vision_pred": "vision decoder (FDM) prediction of goal_feats",
        "out.action_pred": "action decoder reconstruction",
        "loss.vision": "mean_b (1 - mean_patches cos(vision_pred, goal_feats)) (eval, = train w/o dropout)",
        "loss.vision_cos_sim": "official vision_cos_sim diagnostic (mean cos)",
        "loss.vision_per_sample": "1 - mean_patches cos, per row (recomputed here; its mean == loss.vision)",
        "loss.action": "masked Smooth-L1 (beta 0.5), per row sum/|mask|, batch mean",
        "loss.action_per_sample": "official per_sample_loss of the action decoder",
        "loss.vq": "RVQ loss (non-legacy: beta_k*commit + codebook, summed over stages)",
        "loss.total": "1.0*vision + 0.5*action + 0.25*vq (tiny config weights)",
        "ms.pv": "multi-scenario per-row pv (rows [0,B) both, [B,2B) vision-only, [2B,3B) action-only)",
        "ms.pa": "multi-scenario per-row pa",
        "ms.unit_tokens": "fusion output on the 3B rows",
        "ms.before_quant": "before_quant on the 3B rows",
        "ms.indices": "RVQ indices on the 3B rows (48 rows > 25: torch.cdist uses the mm formula)",
        "ms.loss.vision": "multi-scenario vision cosine loss (mean over 3B rows)",
        "ms.loss.vision_cos_sim": "multi-scenario mean cos",
        "ms.loss.action": "multi-scenario action loss (mean over 3B rows)",
        "ms.loss.vq": "RVQ loss over the 3B rows",
        "ms.loss.total": "multi-scenario total",
        "ms.vq_active_codes": "[scenario (both, vision_only, action_only), stage] number of distinct codes",
        "act.before_quant": "inference entry, return_motion_token_ids_only=True, pv=0, pa=1 on all rows",
        "act.quant": "same call: quantized",
        "act.indices": "same call: indices",
        "act.unit_tokens": "same call: fusion output (= SP(align_action(action_tokens)))",
        "def.before_quant": "inference entry without pv/pa (defaults 1/1 = fused route; what the VLA uses)",
        "def.quant": "same call: quantized",
        "def.indices": "same call: indices",
        "extra.dino_interp42_feats": "DINOv2 wrapper output for in.dino_interp42_images",
        "extra.dino_interp70_feats": "DINOv2 wrapper output for in.dino_interp70_images",
        "dbg.dino_obs_hidden_states": "all DINOv2 hidden_states (0 = embeddings, i = after block i), with CLS",
        "dbg.dino_obs_last_hidden_state": "DINOv2 last_hidden_state (final LN applied; NOT used by UniT)",
        "dbg.fusion_visual_path": "SP(align_visual(visual_tokens))",
        "dbg.fusion_action_path": "SP(align_action(action_tokens))",
        "dbg.fusion_fused_path": "SP(align_fused(fusion M-Former queries))",
        "dbg.fusion_mformer_queries": "fusion M-Former(cond=visual_tokens, target=action_tokens) first Q tokens",
        "dbg.action_decoder_mformer_queries": "action decoder M-Former(cond=state_features, target=goal_embeds) first Q",
        "dbg.vq_stage1_input": "stage-1 residual before_quant - stage-0 STE output",
        "dbg.vq_dist0": "torch.cdist(before_quant rows, codebook 0) as computed by torch (16 rows: direct formula)",
        "dbg.vq_dist1": "torch.cdist(stage-1 residual rows, codebook 1)",
    }
    for sc in ("both", "vision_only", "action_only"):
        D[f"ms.loss.{sc}_vision"] = f"official {sc}_vision_cos_loss (rows of that scenario)"
        D[f"ms.loss.{sc}_action"] = f"official {sc}_action_recon_loss"
    return D.get(name, "")


# ---------------------------------------------------------------------------------------------
def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--unit-repo", required=True, type=Path, help="checkout of xpeng-robotics/UniT (f1fac18)")
    ap.add_argument("--max-seeds", type=int, default=200)
    ap.add_argument("--keys-tsv", type=Path, default=None,
                    help="optional official state_dict key list (name<TAB>shape) to compare the key structure with")
    args = ap.parse_args()
    unit_repo = args.unit_repo.resolve()

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    stub_notes = install_stubs(unit_repo)
    sys.path.insert(0, str(unit_repo))

    import transformers
    with contextlib.redirect_stdout(sys.stderr):
        train_mod = importlib.import_module("gr00t.model.gr00t_n1_tokenizer_unit")
        inf_mod = importlib.import_module("gr00t.model.gr00t_n1_tokenizer_unit_inference")
    import safetensors

    cfg_dict = tiny_config_dict(unit_repo)
    CKPT_DIR.mkdir(parents=True, exist_ok=True)
    (CKPT_DIR / "dinov2").mkdir(exist_ok=True)
    (CKPT_DIR / "dinov2" / "config.json").write_text(json.dumps(tiny_dinov2_config_dict(), indent=2) + "\n")
    (CKPT_DIR / "config.json").write_text(json.dumps(cfg_dict, indent=2) + "\n")

    inp = make_inputs()

    # ---------------- seed search ----------------
    chosen = None
    tried = []
    for seed in range(args.max_seeds):
        m = build(inf_mod.GR00T_Tokenizer, inf_mod.GR00T_Tokenizer_Config, cfg_dict, seed)
        gen = torch.Generator().manual_seed(seed)
        reinit_(m, gen)
        set_codebooks_(m, inp, gen)
        m.eval()
        gaps = []
        distinct = []
        for pv, pa in ((inp["pv"], inp["pa"]), (torch.ones(B, dtype=torch.int64),) * 2,
                       (torch.ones(B, dtype=torch.int64), torch.zeros(B, dtype=torch.int64)),
                       (torch.zeros(B, dtype=torch.int64), torch.ones(B, dtype=torch.int64))):
            rec = Recorder(m, [])
            with torch.no_grad():
                e = m(batch_dict(inp, pv, pa), return_motion_token_ids_only=True)
            rec.close()
            gaps += vq_gaps(m, [rec.pre["vq.layers.0"][0], rec.pre["vq.layers.1"][0]])
            if not distinct:
                distinct = [int(torch.unique(e["indices"][..., s]).numel()) for s in range(2)]
        g = min(gaps)
        tried.append((seed, g, distinct))
        if g > MIN_GAP_WANTED and min(distinct) >= MIN_DISTINCT_CODES:
            chosen = (seed, m)
            break
    if chosen is None:
        raise SystemExit(f"no seed satisfied the VQ gap criterion: {tried}")
    seed, model_inf = chosen
    print(f"seed {seed} chosen (tried {len(tried)}): min gap {tried[-1][1]:.4g}, distinct codes {tried[-1][2]}",
          file=sys.stderr)
    sd = OrderedDict((k, v.detach().clone()) for k, v in model_inf.state_dict().items())

    # training class with the same weights (strict load => same parameter set)
    model_tr = build(train_mod.GR00T_Tokenizer, train_mod.GR00T_Tokenizer_Config, cfg_dict, seed)
    model_tr.load_state_dict(sd, strict=True)
    model_tr.eval()
    assert list(model_tr.state_dict().keys()) == list(sd.keys())

    # ---------------- facts checked at runtime ----------------
    facts = OrderedDict()
    facts["vq_legacy"] = [model_tr.vq.layers[i].legacy for i in range(2)]
    facts["vq_beta"] = [model_tr.vq.layers[i].beta for i in range(2)]
    facts["vq_l2_norm"] = [getattr(model_tr.vq.layers[i].config, "l2_norm", False) for i in range(2)]
    facts["vq_code_restart"] = [model_tr.vq.layers[i].code_restart for i in range(2)]
    facts["mformer_legacy"] = {n: m.embeddings.legacy for n, m in (
        ("vision_branch", model_tr.vision_branch.m_former), ("action_branch", model_tr.action_branch.m_former),
        ("fusion", model_tr.fusion.m_former), ("action_decoder", model_tr.action_decoder.m_former))}
    fc = model_tr.fusion.m_former.config
    facts["fusion_mformer"] = dict(layers=fc.num_hidden_layers, heads=fc.num_attention_heads,
                                   intermediate=fc.intermediate_size, hidden_dropout=fc.hidden_dropout_prob,
                                   attn_dropout=fc.attention_probs_dropout_prob, max_seq_len=fc.max_seq_len)
    facts["max_seq_len"] = {n: m.embeddings.max_seq_len for n, m in (
        ("vision_branch", model_tr.vision_branch.m_former), ("action_branch", model_tr.action_branch.m_former),
        ("fusion", model_tr.fusion.m_former), ("action_decoder", model_tr.action_decoder.m_former))}
    facts["attn_impl"] = {
        "dinov2": model_tr.vision_branch.vision_model.model.config._attn_implementation,
        "vision_mformer": model_tr.vision_branch.m_former.config._attn_implementation,
        "action_mformer": model_tr.action_branch.m_former.config._attn_implementation,
        "fusion_mformer": model_tr.fusion.m_former.config._attn_implementation,
        "vision_decoder": model_tr.vision_decoder.transformer.config._attn_implementation,
        "action_decoder_mformer": model_tr.action_decoder.m_former.config._attn_implementation,
    }
    facts["n_state_dict_keys"] = len(sd)
    facts["n_params"] = int(sum(v.numel() for v in sd.values()))
    nonpersistent = sorted(set(n for n, _ in model_tr.named_buffers()) - set(sd))
    facts["non_persistent_buffers"] = nonpersistent
    # key structure vs. the official (full-size) key list
    tsv = args.keys_tsv
    if tsv is not None and tsv.is_file():
        norm = lambda k: re.sub(r"\.\d+\.", ".N.", k)  # noqa: E731
        off = set(norm(l.split("\t")[0]) for l in tsv.read_text().splitlines() if l.strip())
        ours = set(norm(k) for k in sd)
        facts["key_structure_matches_official_tsv"] = (off == ours, sorted(off ^ ours)[:10])
    # does the config-class default for reconstruction_loss_weights exist?
    facts["config_class_has_default_loss_weights"] = hasattr(train_mod.GR00T_Tokenizer_Config(),
                                                             "reconstruction_loss_weights")
    facts["config_class_has_default_fusion_cfg"] = hasattr(train_mod.GR00T_Tokenizer_Config(), "fusion_cfg")

    # ---------------- f32 and f64 runs ----------------
    res32, info32 = run_official(model_tr, inp, torch.float32, entry_model=model_inf)
    # f64 copies.  copy.deepcopy(model) is impossible: the RVQ stage configs are instances of the
    # local `DictConfig` class whose __getattr__ returns None for ANY missing name
    # (vector_quantizer.py:459-463), so deepcopy's `y.__setstate__(state)` calls None.  Equivalent:
    # rebuild the same official class, load the same state_dict (strict), .double().
    facts["f64_models"] = ("official class rebuilt + load_state_dict(strict=True) + .double() "
                           "(copy.deepcopy fails: RVQ DictConfig.__getattr__ returns None for __setstate__)")
    tr64 = build(train_mod.GR00T_Tokenizer, train_mod.GR00T_Tokenizer_Config, cfg_dict, seed)
    tr64.load_state_dict(sd, strict=True)
    tr64 = tr64.double()
    inf64 = build(inf_mod.GR00T_Tokenizer, inf_mod.GR00T_Tokenizer_Config, cfg_dict, seed)
    inf64.load_state_dict(sd, strict=True)
    inf64 = inf64.double()
    res64, info64 = run_official(tr64, inp, torch.float64, entry_model=inf64)

    # weights unchanged by the train-mode forwards (code restart only fires every 100 steps)
    for k, v in model_tr.state_dict().items():
        assert torch.equal(v, sd[k]), k

    # ---------------- gaps ----------------
    gap_table = OrderedDict()
    for route, zs in info32["stage_inputs"].items():
        gap_table[route] = vq_gaps(model_tr, zs)
    min_gap = min(min(v) for v in gap_table.values())
    # which cdist formula torch picks, and whether the other one would change any index
    cd = OrderedDict()
    for route, zs in info32["stage_inputs"].items():
        for st, z in enumerate(zs):
            x = z.reshape(-1, D_VQ)
            c = model_tr.vq.layers[st].embedding.weight.detach()
            dflt = torch.cdist(x, c)
            direct = torch.cdist(x, c, compute_mode="donot_use_mm_for_euclid_dist")
            mm = torch.cdist(x, c, compute_mode="use_mm_for_euclid_dist")
            used = "direct" if torch.equal(dflt, direct) else ("mm" if torch.equal(dflt, mm) else "?")
            same = torch.equal(direct.argmin(1), mm.argmin(1))
            cd[f"{route}/stage{st}"] = f"{x.shape[0]} rows: {used}{'' if same else ' (INDICES DIFFER between formulas)'}"
    facts["cdist_formula_used"] = dict(cd)
    assert min_gap > 1e-3, gap_table

    # ---------------- noise floors ----------------
    noise = OrderedDict()
    for k, v in res32.items():
        w = res64[k]
        if v.dtype in (torch.int64, torch.bool):
            noise[k] = "equal" if torch.equal(v, w) else "DIFFERENT"
        else:
            noise[k] = f"{(v.double() - w).abs().max().item():.2e}"
    for k in ("out.indices", "act.indices", "def.indices", "ms.indices"):
        assert noise[k] == "equal", (k, noise[k])

    # ---------------- refs file ----------------
    refs = OrderedDict()
    refs["in.actions"] = inp["actions"]
    refs["in.action_mask"] = inp["action_mask"]
    refs["in.state"] = inp["state"]
    refs["in.embodiment_id"] = inp["embodiment_id"]
    refs["in.imagenet_obs_images"] = inp["imagenet_obs_images"]
    refs["in.imagenet_goal_images"] = inp["imagenet_goal_images"]
    refs["in.pv"] = inp["pv"]
    refs["in.pa"] = inp["pa"]
    refs["in.dino_interp42_images"] = inp["interp42"]
    refs["in.dino_interp70_images"] = inp["interp70"]
    for k, v in res32.items():
        refs[k] = v
    for k, v in refs.items():
        assert v.dtype in (torch.float32, torch.int64, torch.bool), (k, v.dtype)
    save_safetensors_sorted(refs, REFS_PATH)

    # ---------------- checkpoint ----------------
    for k, v in sd.items():
        assert v.dtype == torch.float32, k
    save_safetensors_sorted(sd, CKPT_DIR / "model.safetensors", metadata={"format": "pt"})

    # ---------------- round trips ----------------
    from safetensors.torch import load_file

    def same_outputs(m2):
        m2.eval()
        with torch.no_grad():
            e = m2(batch_dict(inp, torch.zeros(B, dtype=torch.int64), torch.ones(B, dtype=torch.int64)),
                   return_motion_token_ids_only=True)
            e2 = m2(batch_dict(inp, inp["pv"], inp["pa"]))
        return (torch.equal(e["before_quant"], res32["act.before_quant"]) and torch.equal(e["indices"], res32["act.indices"])
                and torch.equal(e2["loss"].reshape(1), res32["loss.total"]))

    # (a) the way a port / a test harness should load it: config.json -> official config class ->
    #     official constructor -> load_state_dict(model.safetensors, strict=True)
    cfg2 = inf_mod.GR00T_Tokenizer_Config.from_pretrained(str(CKPT_DIR))
    with local_dinov2(CKPT_DIR), contextlib.redirect_stdout(sys.stderr):
        m2 = inf_mod.GR00T_Tokenizer(cfg2)
    m2.load_state_dict(load_file(str(CKPT_DIR / "model.safetensors")), strict=True)
    facts["config_json+load_state_dict_roundtrip"] = "bit-identical outputs" if same_outputs(m2) else "MISMATCH"
    # (b) the official loader GR00T_Tokenizer.from_pretrained (inference class)
    import io
    buf = io.StringIO()
    try:
        with local_dinov2(CKPT_DIR), contextlib.redirect_stdout(buf):
            m3 = inf_mod.GR00T_Tokenizer.from_pretrained(str(CKPT_DIR))
        sd3 = m3.state_dict()
        loaded = all(torch.equal(sd3[k], sd[k]) for k in sd)
        err = [l for l in buf.getvalue().splitlines() if "Load pretrained model error" in l]
        facts["official_from_pretrained"] = (
            ("weights loaded, " + ("bit-identical outputs" if same_outputs(m3) else "MISMATCH")) if loaded else
            f"DOES NOT LOAD THE CHECKPOINT: {err[0] if err else '?'} -> falls back to cls(config) = random init")
    except Exception as ex:  # pragma: no cover
        facts["official_from_pretrained"] = f"raised {ex!r}"
    sys.stderr.write(buf.getvalue())

    # ---------------- README ----------------
    write_readme(cfg_dict, refs, noise, gap_table, min_gap, facts, info32, info64, seed, tried, stub_notes,
                 versions=dict(torch=torch.__version__, transformers=transformers.__version__,
                               safetensors=safetensors.__version__, numpy=np.__version__))

    for p in (CKPT_DIR / "config.json", CKPT_DIR / "dinov2" / "config.json", CKPT_DIR / "model.safetensors",
              REFS_PATH, README_PATH):
        print(f"{sha256(p)}  {p.relative_to(REPO_ROOT)}  ({p.stat().st_size} bytes)")
    print(json.dumps({k: (v if not isinstance(v, tuple) else list(v)) for k, v in facts.items()}, default=str, indent=1))
    print("min gap", min_gap, "manual-vs-hook max diff", info32["manual_max"], info64["manual_max"],
          "train(single, no dropout)-vs-eval", info32["train_single_maxdiff"])


def write_readme(cfg, refs, noise, gap_table, min_gap, facts, info32, info64, seed, tried, stub_notes, versions):
    L = []
    w = L.append
    w("# UniT tokenizer parity data (tiny random-weight model)")
    w("")
    w("Generated by `tools/make_unit_refs.py` from the **official** UniT PyTorch code "
      "(xpeng-robotics/UniT, commit `f1fac18`, imported unmodified; patched only from outside). "
      "Do not edit by hand; regenerate with")
    w("")
    w("```sh")
    w(".venv/bin/python tools/make_unit_refs.py --unit-repo /path/to/UniT   # from the repository root; .venv: torch 2.5.1, transformers 4.51.3, safetensors, numpy<2")
    w("```")
    w("")
    w(f"Environment: torch {versions['torch']} (CPU, 1 thread, deterministic algorithms), transformers "
      f"{versions['transformers']}, safetensors {versions['safetensors']}, numpy {versions['numpy']}. "
      "Running it twice gives byte-identical files (checked).")
    w("")
    w("## Files")
    w("")
    w("| file | content |")
    w("|---|---|")
    w("| `unit_tiny/config.json` | tiny tokenizer config in the official `config.json` format (the official "
      "`gr00t_tokenizer_mix_unified_eef_dino.json` with values replaced; same keys and nesting) |")
    w("| `unit_tiny/dinov2/config.json` | tiny `Dinov2Config` (HF format); `backbone_cfg.dinov2_path = \"dinov2\"` "
      "is resolved relative to `unit_tiny/` |")
    w(f"| `unit_tiny/model.safetensors` | full official `state_dict()` ({facts['n_state_dict_keys']} tensors, "
      f"{facts['n_params']} params, float32, official key names incl. `vision_branch.vision_model.model.*`; "
      "non-persistent buffers excluded), safetensors metadata `{\"format\": \"pt\"}` |")
    w("| `unit_tiny_refs.safetensors` | inputs (`in.*`) and reference outputs (see below) |")
    w("")
    w("Loading check: official config class `.from_pretrained(unit_tiny)` + official constructor + "
      "`load_state_dict(model.safetensors, strict=True)` reproduces the references: "
      f"**{facts['config_json+load_state_dict_roundtrip']}**. The official `GR00T_Tokenizer.from_pretrained(unit_tiny)` "
      f"however: **{facts['official_from_pretrained']}** (see discrepancy 16).")
    w("")
    w("## How it was made")
    w("")
    w("* Official modules imported from the UniT checkout; stubs: " + "; ".join(stub_notes) + ".")
    w("* DINOv2: the official constructor does `Dinov2Model.from_pretrained(config.backbone_cfg['dinov2_path'])` "
      "(`gr00t/model/gr00t_n1_tokenizer_unit.py:224-230`, `..._inference.py:153-158`). The script temporarily "
      "replaces `Dinov2Model.from_pretrained` by `Dinov2Model(Dinov2Config.from_pretrained(<unit_tiny>/dinov2))` "
      "(random weights, nothing downloaded, `HF_HUB_OFFLINE=1`). The result is wrapped by the official "
      "`DINOv2Wrapper` and stored under `vision_branch.vision_model.model.*`.")
    w(f"* `torch.manual_seed(seed)` before construction; then EVERY parameter is re-initialised from "
      f"`torch.Generator().manual_seed(seed)`: Linear/Conv2d/CSConv/CSLinear weights N(0, 1/fan_in), all biases "
      "N(0, 0.1²), LayerNorm and CSLN weights 1 + 0.1·N, their biases 0.1·N, DINOv2 layer-scale 1 + 0.2·N, "
      "M-Former latent/sep tokens and both token-type rows 0.5·N (rows independent), all position embeddings "
      "and `pos_embed` 0.2·N, DINOv2 cls/mask tokens 0.5·N (codebooks: see next item).")
    w(f"* Seed search: the first seed (from 0) whose min best-vs-second-best VQ distance gap over every VQ call "
      f"recorded here exceeds {MIN_GAP_WANTED:g} and that uses ≥ {MIN_DISTINCT_CODES} distinct codes per stage "
      f"on the main batch: **seed {seed}** (tried {len(tried)}).")
    w("* Inputs come from `torch.Generator().manual_seed(1234)` (independent of the model seed).")
    w("* All `out.*`, `loss.*`, `act.*`, `def.*`, `extra.*`, `dbg.*` are computed in **eval** mode. Intermediate "
      "tensors are captured with forward hooks during the official `forward(inputs)`; the same chain re-done by "
      "calling the official submodules in sequence agrees "
      f"(max |diff| {info32['manual_max']:.1e} in f32, {info64['manual_max']:.1e} in f64; indices equal). "
      "`out.action_pred` also equals the official `get_action()` output, and `out.before_quant / quantized / "
      "indices` equal the inference entry `forward(..., return_motion_token_ids_only=True)` with the same pv/pa.")
    w("* `loss.*`: the official forward computes the losses whenever `action_mode=False`, also in eval "
      "(multi-scenario is only active in training mode). Cross-check: training class in **train mode** with "
      "dropout off (every `nn.Dropout.p = 0`, every HF attention `dropout_prob = 0`) and "
      "`use_multi_scenario_training = False` gives the same losses "
      f"(max |diff| {info32['train_single_maxdiff']:.1e}).")
    w("* `ms.*`: training class, train mode, dropout off as above, `use_multi_scenario_training = True` "
      "(the 3×B expansion; batch pv/pa are overridden). No `unit_fusion_distill` weight.")
    w("* Both classes are built: the inference class (`gr00t_n1_tokenizer_unit_inference.py`) for the entry "
      "point, the training class (`gr00t_n1_tokenizer_unit.py`) loaded with `load_state_dict(strict=True)` from "
      "the inference instance (identical parameter sets) for everything else.")
    w(f"* f64 noise floor: {facts['f64_models']}, the same computations in float64, max |f32 − f64| per tensor.")
    w("")
    w("## Tiny config")
    w("")
    w(f"H = {H}, Q = {Q}, action_dim = state_dim = 128, action_horizon 16, max_num_embodiments E = {E} "
      f"(in `action_encoder_cfg` and `action_decoder_cfg`, where the code reads it), B = {B}.")
    w("")
    w("| part | values |")
    w("|---|---|")
    w("| DINOv2 (`dinov2/config.json`) | hidden 32, 3 layers, 4 heads, mlp_ratio 3 (fc1 96), patch 14, "
      "image_size 56 (4×4 = 16 patches + CLS), LN eps 1e-6, layer-scale, no swiglu, `dinov2_layer_index -2` |")
    w("| vision M-Former | 2 layers, 4 heads, I 64, `max_seq_len 64` (used: Q+16+1+16 = 37) |")
    w("| action encoder | 128→32 stem k5 stride 2, 2 res blocks (dilation 1, 2), M-Former 2 layers/4 heads/I 64, "
      "max_seq_len Q+1+1+8 = 14 |")
    w(f"| fusion (no `m_former_cfg`) | layers = num_layers = 2, heads = max(1, 32//64) = **1**, I = 4H = **128**, "
      f"dropout **0.1** (runtime: {facts['fusion_mformer']}) |")
    w("| RVQ | 2 stages × 16 codes × 8 dims, beta 0.5 / 0.1 |")
    w("| vision decoder | 2 layers, 4 heads, I 64, num_patches 16, is_io_hidden_states true, query_fusion_mode add |")
    w("| action decoder | M-Former 2 layers/4 heads/I 64 (max_seq_len 2Q+2 = 10), 2 res blocks (dilation 1), "
      "interp 8→16, proj conv k5 |")
    w("| loss weights | vision 1.0, action 0.5, vq_commitment 0.25 (deliberately distinct), lpips off |")
    w("")
    w("Inputs: `embodiment_id = [0, 1, 3, 2]`; action widths (valid dims) 29 / 8 / 5 / 57, state widths "
      "58 / 8 / 10 / 57 (padding = exact zeros, `action_mask` true on valid dims); `pv = [1, 0, 1, 1]`, "
      "`pa = [1, 1, 0, 1]` (rows: both, action-only, vision-only, both); images `[B,1,3,56,56]` random normal.")
    w("")
    w("Decisions forced by the official code (differ from the brief):")
    w("")
    w("* **DINOv2 hidden = vision-decoder hidden = H = 32** (brief: 48). `VisionBranchEncoder` reshapes the DINOv2 "
      "features with `.reshape(batch_size, -1, self.hidden_size)` (`vision_branch_encoder.py:121-122`) — with a "
      "different DINOv2 width this silently re-chunks the features instead of failing — and overwrites the "
      "M-Former `input_hidden_size` with `hidden_size` (`vision_branch_encoder.py:76`). The vision decoder's "
      "`query_pooling_layer` is `Linear(query_num·hidden, hidden)` applied to `quantized_up.reshape(B,1,Q·H)` and its "
      "`patch_embeddings` / `decoder` are `Linear(hidden, hidden)` whose output is compared to the DINOv2 features "
      "(`modeling_lmd_vit.py:21,28,45-48`, `latent_motion_decoder.py:22`). So in UniT: DINOv2 width = tokenizer "
      "H = vision-decoder H. `input_hidden_size` keys in the sub-configs are never effective.")
    w("* Consequently `out.obs_feats` etc. are `[B,16,32]`, not `[B,16,48]`.")
    w("* The DINOv2 pos-embedding interpolation is not exercised at 56×56 (HF returns the table unchanged when "
      "`num_patches == num_positions and height == width`, `modeling_dinov2.py:93`), while the real model always "
      "interpolates (518 → 224: 37×37 → 16×16). Hence the extra `extra.dino_interp42_feats` (4×4 → 3×3, "
      "downsampling like the real case) and `extra.dino_interp70_feats` (4×4 → 5×5).")
    w("")
    w("## Tensors in `unit_tiny_refs.safetensors`")
    w("")
    w("Scalars are shape `[1]`. Float tensors are float32; `noise` = max |f32 − f64| of the same official "
      "computation (for int/bool: whether f32 and f64 agree).")
    w("")
    w("| name | dtype | shape | noise | meaning |")
    w("|---|---|---|---|---|")
    for k in sorted(refs):
        v = refs[k]
        dt = str(v.dtype).replace("torch.", "")
        w(f"| `{k}` | {dt} | {list(v.shape)} | {noise.get(k, '—')} | {describe(k)} |")
    w("")
    w("Suggested tolerance for an f32 port: atol 1e-4 / rtol 1e-4 on features and losses (the f32-vs-f64 "
      "floor above is ≤ 5e-6), exact match on indices.")
    w("")
    w("## VQ distance gaps")
    w("")
    w("Exact (float64) gap between the best and second-best codebook distance, minimum over all rows, per "
      "route and stage:")
    w("")
    w("| VQ call | stage 0 | stage 1 |")
    w("|---|---|---|")
    names = dict(main="main batch (in.pv/in.pa)", act="action-only route (act.*)",
                 default="default pv=pa=1 (def.*)", vis="vision-only route", ms="multi-scenario 3B rows (ms.*)")
    for r, g in gap_table.items():
        w(f"| {names[r]} | {g[0]:.4g} | {g[1]:.4g} |")
    w("")
    w(f"Overall minimum gap: **{min_gap:.4g}** (brief requires > 1e-3). Distinct codes on the main batch: "
      f"{tried[-1][2]} (stage 0, stage 1).")
    w("")
    w("## Runtime facts (checked by the script)")
    w("")
    for k, v in facts.items():
        w(f"* `{k}`: `{v}`")
    w("")
    w(DISCREPANCIES)
    README_PATH.write_text("\n".join(L) + "\n")


DISCREPANCIES = r"""## Differences between the official code and `UNIT_SPEC.md`, and surprises

Line numbers refer to the official files at commit `f1fac18`.

1. **`torch.cdist` formula at the tiny size** (spec §5, §12.10 say the matrix-product formula is "always" used).
   torch (`aten/src/ATen/native/Distance.cpp`, default `compute_mode`) uses
   `sqrt(clamp(|x|²+|c|²−2x·c, 0))` only if **either operand has more than 25 rows**; otherwise it uses the direct
   `sqrt(Σ(x−c)²)`. At the official size the codebook has 128 rows, so it is always the mm form there. At this
   tiny size (16 codes, B·Q = 16 rows) the main batch, `act.*` and `def.*` use the **direct** formula, while the
   multi-scenario call (3B·Q = 48 rows) uses the **mm** formula. With the gaps above, either formula gives the
   same indices; `dbg.vq_dist*` are the direct-formula distances.
   (`tokenizer/vector_quantizer.py:195`: `d = torch.cdist(z_flattened, embedding_weight)`; argmin at :197.)
2. **The DINOv2 width must equal `hidden_size`** (not stated in the spec): see "Decisions forced" above
   (`vision_branch_encoder.py:76,121-122`, `modeling_lmd_vit.py:21,28`). A mismatch does not raise; the
   `reshape(batch_size, -1, hidden_size)` re-chunks the features.
3. **`hidden_states[-2]` in code** (`gr00t_n1_tokenizer_unit.py:76-88`, `DINOv2Wrapper.forward`): for any
   `layer_index != -1` the wrapper forces `output_hidden_states=True` and takes
   `outputs.hidden_states[layer_index][:, 1:, :]`. HF `Dinov2Encoder` builds `hidden_states` as
   `(embedding output, output of block 1, …, output of block N)` (N+1 entries; `modeling_dinov2.py:475-500`),
   **without** the final `layernorm` (that is applied only to `last_hidden_state`). So `[-2]` = output of block
   N−1 (block 23 of 24 for DINOv2-L; block 2 of 3 here). The last block and the final DINOv2 LayerNorm are computed
   but unused (their weights are still in the state_dict). Matches the spec; verified
   (`dbg.dino_obs_hidden_states[2][:,1:] == out.obs_feats`). The CLS is dropped by `[:, 1:]`; DINOv2 has no
   register tokens.
4. **DINOv2 positional interpolation** (spec §3.1): `modeling_dinov2.py:79-117` — returns the table unchanged when
   `num_patches == num_positions and height == width` (no-op at 56×56 here), else bicubic, `align_corners=False`,
   **no antialias**, `size=(h//14, w//14)` (not a scale factor), always computed in **float32** (`.to(torch.float32)`
   … `.to(target_dtype)`), so even the f64 model rounds the interpolated table to f32. CLS position kept.
5. **How sub-configs become ViT configs** (spec §10 is correct; details): every `m_former_cfg` / the
   `vision_decoder_cfg` dict is splatted into `transformers.ViTConfig(**cfg)` (unknown keys such as `query_num`,
   `input_hidden_size`, `max_seq_len`, `is_io_hidden_states`, `latent_motion_dim` become plain attributes), then
   the owner overwrites `query_num`, `hidden_size`, `input_hidden_size = hidden_size` (+ `max_seq_len`,
   `num_patches` for the action encoder / fusion / action decoder): `vision_branch_encoder.py:71-76`,
   `action_branch_encoder.py:340-347`, `visual_action_fusion.py:58-66`, `action_branch_decoder.py:199-205`.
   The vision branch keeps its own `max_seq_len` (positions table `[1, max_seq_len, H]`, only the first
   `Q+2N+1` rows used). The vision decoder takes `vision_decoder_cfg` as is (`gr00t_n1_tokenizer_unit.py:296`).
   All other ViT fields are HF defaults (`hidden_act="gelu"` exact, `layer_norm_eps=1e-12`, `qkv_bias=True`).
   Note the defaults used when `m_former_cfg` is absent differ per module: vision branch 4 layers / H//64 heads /
   4H / dropout 0.1 (`vision_branch_encoder.py:79-88`), action encoder and action decoder 4 layers /
   `H // 64` heads (no `max(1, ·)`, so H < 64 would give 0 heads) / 4H / dropout = `config.dropout`
   (`action_branch_encoder.py:351-362`, `action_branch_decoder.py:208-219`), fusion `fusion_cfg.num_layers`
   (default 4) / `max(1, H//64)` / 4H / dropout 0.1 (`visual_action_fusion.py:68-80`). The spec's §10 row
   for the action decoder ("else defaults: 4 layers, H/64 heads, 4H") omits that the dropout default is
   `config.dropout`.
6. **Fusion M-Former at H = 32**: `num_attention_heads = max(1, 32 // 64) = 1` (head_dim 32), intermediate
   `4H = 128`, hidden + attention dropout 0.1 (`visual_action_fusion.py:68-80`; the constructor's `dropout=0.1`
   default at :29 — `QFormerVisualActionFusion` is built without `dropout=` at `gr00t_n1_tokenizer_unit.py:260-264`).
   `fusion_cfg.num_attention_heads` (4 in the tiny JSON, 16 official) and `fusion_cfg.dropout` are ignored. A port
   must derive the head count as `max(1, H // 64)`, not read it from `fusion_cfg`. (Spec §4 is right.)
7. **Legacy flags** (spec §1.5 and §5 are right; verified at runtime, see facts): M-Former
   `legacy = True` because `ViTConfig` has no `legacy` attribute (`m_former.py:35-38`) ⇒ token-type row 1 unused
   (`m_former.py:76-81`); RVQ stages get `legacy = None` via the `DictConfig.__getattr__` wrapper
   (`vector_quantizer.py:459-464`, `:133`) ⇒ non-legacy loss `beta·mean((sg(e)−z)²) + mean((e−sg(z))²)`
   (`:204-206`); the top-level `vq_cfg.legacy` default (True, `:77`) is never propagated to the stages
   (`:425-434`); `l2_norm` likewise `None` ⇒ off.
8. **Config-class defaults do not exist for `default_factory` fields** (spec §7 says "Class default if the key is
   missing: vq_commitment 0.25"): `GR00T_Tokenizer_Config` is a `@dataclass` with its own `__init__`
   (`gr00t_n1_tokenizer_unit.py:110-185`); `dataclasses` removes the class attribute of fields declared with
   `default_factory` (`reconstruction_loss_weights`, `fusion_cfg`), and the custom `__init__` never sets them, so
   a config.json without `reconstruction_loss_weights` (or `fusion_cfg`) raises `AttributeError` in the
   constructor (see facts `config_class_has_default_*`). If the dict is present but lacks `vq_commitment`, the
   forward raises `KeyError` (`self.loss_weights['vq_commitment']`, `:705`). There is no 0.25 fallback in practice.
9. **Losses are computed in eval mode too**: `forward(inputs)` computes and returns vision / action / vq / total
   losses whenever `action_mode=False`, regardless of `self.training` (`gr00t_n1_tokenizer_unit.py:613-712`);
   only multi-scenario expansion (`:516-520`), VQ code restart (`vector_quantizer.py:179-187`) and dropout depend
   on training mode. The vision loss (DINO mode) is computed on `quantized_up` **without** `pos_embed`
   (`:621-624`), the action decoder gets `quantized_up + pos_embed` (`:609`). Matches the spec.
10. **Multi-scenario VQ bookkeeping**: in train mode each VQ forward increments `internal_step` and accumulates
    `usage` (non-persistent buffers); at step 100 (then every 100) dead codes are overwritten **in place** in the
    codebook (`vector_quantizer.py:179-187, 248-288`). The script restores the buffers after its two train-mode
    forwards and checks that no weight changed.
11. **Attention implementation**: every HF module (the M-Formers, the vision decoder and DINOv2) is built with
    `_attn_implementation = "sdpa"` (autoset in `PreTrainedModel.__init__`, also for directly constructed
    `MFormer(ViTConfig)`), see facts `attn_impl`. SDPA and eager differ only by rounding.
12. **Action-decoder interpolation**: `F.interpolate(mode='linear', align_corners=False)` 8 → 16
    (`action_branch_decoder.py:111-115`) happens after the upsample-layer CSLN and before `proj_conv`; the
    decoder's `upsample_stride` and `use_dilation` are unused (res blocks always dilation 1,
    `action_branch_decoder.py:140-144`). Matches the spec.
13. **State / mask handling**: `state` must be 3-D (`torch.bmm` in `CategorySpecificLinear.forward`,
    `action_branch_encoder.py:137-140`); `action_mask` is multiplied as bool into the Smooth-L1 (beta 0.5) and
    the per-sample denominator is `mask.sum().clamp(min=1)` (`action_branch_decoder.py:328-337`). Matches the spec.
14. `prepare_input` casts every floating input (images, action, state) to the model dtype (`self.dtype` =
    `action_decoder` parameter dtype, `gr00t_n1_tokenizer_unit.py:482-492, 1035-1038`), so the f64 model runs
    entirely in f64 (except the DINOv2 pos-embedding interpolation, item 4).
15. Import side effects: `gr00t/model/__init__.py` imports the whole VLA (`GR00T_N1_5`, policy); the tokenizer
    modules themselves need only torch, transformers, numpy, `tree` (dm-tree, only for `map_structure`),
    `einops` (only for the unused ema/fsq VQ variants) and huggingface_hub (inference class).
16. **The official `GR00T_Tokenizer.from_pretrained` does not load checkpoints** (not in the spec; both classes,
    `gr00t_n1_tokenizer_unit_inference.py:616-628`, `gr00t_n1_tokenizer_unit.py:894-906`). HF
    `PreTrainedModel.from_pretrained` builds the model inside `no_init_weights()`, which replaces every
    `torch.nn.init.*` function by a no-op returning `None` (transformers 4.51.3 `modeling_utils.py:219-241`; identical
    in 4.52.0, the version pinned in the repo's `pyproject.toml:45`). `LatentMotionDecoder.__init__` does
    `self.decoder.weight.data = nn.init.trunc_normal_(...).to(...)` (`latent_motion_decoder.py:24-27`, DINO
    mode), so the constructor raises `'NoneType' object has no attribute 'to'`; the `except` branch prints
    "Load pretrained model error … Initializing model from config..." and returns `cls(config)` — **randomly
    initialised** (only DINOv2 comes from `dinov2_path`). Verified here (facts `official_from_pretrained`). A port must
    load the safetensors by key name (as done in the round-trip check), and anyone producing references from a real
    checkpoint with the official loader must check for that message.
17. **`dinov2_path_override` is dead code** (spec §12.2 says the inference loader supports it): it is written into
    `model_config` (`gr00t_n1_tokenizer_unit_inference.py:584-587`), but that object is never passed on —
    `super().from_pretrained(local_model_path, …)` re-reads `config.json` (`:618-623`) and the fallback re-reads it
    with `AutoConfig.from_pretrained` (`:627`).
18. **Versions**: the spec says transformers 4.51.3; the repo pins `transformers==4.52.0` (4.51.3 is commented out,
    `pyproject.toml:44-45`). The ViT and DINOv2 modelling files of the two versions differ only in docstrings
    (checked by diffing the 4.52.0 wheel), and `no_init_weights` is the same, so 4.51.3 references are valid.
19. `copy.deepcopy(model)` fails (`TypeError: 'NoneType' object is not callable`): the RVQ per-stage `DictConfig`
    (`vector_quantizer.py:459-463`) answers every missing attribute, including `__setstate__`, with `None`.
    The f64 models here are rebuilt and loaded from the f32 state_dict instead (equivalent).
"""


if __name__ == "__main__":
    main()
