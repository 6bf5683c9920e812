#!/usr/bin/env python3
"""Times the OFFICIAL PyTorch UniT tokenizer's action-only encoding (what `encode_actions` does
in the Rust port: action conv encoder + state MLP -> action M-Former -> fusion with pv=0, pa=1 ->
vq_down_resampler = before_quant) at the official configuration, on the CPU.

The official model is built from the repository's own config
(gr00t/model/configs/shared_tokenizer/gr00t_tokenizer_mix_unified_eef_dino.json) with random
weights; DINOv2-L is built from a local Dinov2Config (nothing is downloaded) and is not used by
the action-only route. Imports the stubs of tools/make_unit_refs.py.

    ../torchenv/bin/python tools/bench_unit_ref.py --unit-repo /path/to/UniT [--batch 1,32] [--repeats 5] [--threads 2]

Prints one JSON line per batch size: {"batch": B, "median_ms": ..., "min_ms": ..., "threads": N}.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import importlib
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import make_unit_refs as refs  # noqa: E402  (sets the offline environment first)
import torch  # noqa: E402

# DINOv2-L (facebook/dinov2-large) architecture; weights random, never used on this route.
DINOV2_LARGE = {
    "model_type": "dinov2", "hidden_size": 1024, "num_hidden_layers": 24,
    "num_attention_heads": 16, "mlp_ratio": 4, "patch_size": 14, "image_size": 518,
    "num_channels": 3, "layerscale_value": 1.0, "use_swiglu_ffn": False,
}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--unit-repo", required=True, type=Path)
    ap.add_argument("--batch", default="1,32")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    unit_repo = args.unit_repo.resolve()
    torch.set_num_threads(args.threads)
    refs.install_stubs(unit_repo)
    sys.path.insert(0, str(unit_repo))
    with contextlib.redirect_stdout(sys.stderr):
        inf_mod = importlib.import_module("gr00t.model.gr00t_n1_tokenizer_unit_inference")
    cfg = json.loads((unit_repo / refs.OFFICIAL_JSON).read_text())
    cfg["torch_dtype"] = "float32"
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "dinov2").mkdir()
        (Path(tmp) / "dinov2" / "config.json").write_text(json.dumps(DINOV2_LARGE))
        cfg["backbone_cfg"]["dinov2_path"] = "dinov2"
        torch.manual_seed(0)
        with refs.local_dinov2(Path(tmp)), contextlib.redirect_stdout(sys.stderr):
            model = inf_mod.GR00T_Tokenizer(inf_mod.GR00T_Tokenizer_Config(**copy.deepcopy(cfg)))
    model.eval()
    ab, fu = model.action_branch, model.fusion
    T, A, S, Q = cfg["action_horizon"], cfg["action_dim"], cfg["state_dim"], cfg["query_num"]
    E = cfg["action_encoder_cfg"]["max_num_embodiments"]

    def encode(actions, state, ids, pv, pa):
        feats = ab.action_conv_encoder(actions, ids)
        st = ab.state_encoder(state, ids)
        tokens = ab.m_former(cond_hidden_states=st, target_hidden_states=feats).last_hidden_state[:, :Q]
        # The official fusion always computes all three paths; the visual input is absent on
        # this route, so zeros stand in (the official entry point would run DINOv2 and the
        # vision M-Former on images here as well, which is not timed).
        unit = fu(visual_tokens=torch.zeros_like(tokens), action_tokens=tokens, pv=pv, pa=pa)
        return model.vq_down_resampler(unit)

    for b in [int(x) for x in args.batch.split(",")]:
        g = torch.Generator().manual_seed(b)
        actions = torch.randn(b, T, A, generator=g)
        state = torch.randn(b, 1, S, generator=g)
        ids = torch.arange(b, dtype=torch.int64) % E
        pv, pa = torch.zeros(b, dtype=torch.int64), torch.ones(b, dtype=torch.int64)
        times = []
        with torch.inference_mode():
            out = encode(actions, state, ids, pv, pa)  # warm-up
            assert tuple(out.shape) == (b, Q, cfg["vq_cfg"]["e_dim"]), out.shape
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                encode(actions, state, ids, pv, pa)
                times.append((time.perf_counter() - t0) * 1e3)
        print(json.dumps({"batch": b, "median_ms": statistics.median(times), "min_ms": min(times),
                          "threads": torch.get_num_threads()}), flush=True)


if __name__ == "__main__":
    main()
