"""Per-module times of the official PyTorch model on one frame, for the torch column of ``profile_components.py``.

    python benchmarks/profile_official.py --official-repo /path/ttsa3r --checkpoint /tmp/full512.pth --hw 144x512

The official clone is imported at run time with the CPU arrangements of ``compare_official.py`` (nothing of it is
copied here). One frame of deterministic random pixels; each module is called as the official streaming loop calls
it (``_encode_image``, ``_recurrent_rollout(..., return_attn=True)``, ``pose_retriever.inquire`` /
``update_mem``, ``_downstream_head``) under ``torch.inference_mode()``; best of ``--repeats`` after one warm-up.
Prints one JSON line: ms per module. ``profile_components.py --official-repo ...`` runs this in a subprocess and
prints both columns in one table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import compare_official as co  # the shared official-code arrangements


def best_ms(call, repeats: int) -> float:
    call()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


def profile(args) -> dict:
    repo = co.identify_repo(args.official_repo)
    torch = co._install_official_arrangements(repo["src"])
    torch.set_num_threads(args.threads)
    import dust3r.model as official_model
    import models.croco as croco_module
    import models.pos_embed as pos_embed_module

    rope_cls = co._curope_emulation(torch)
    croco_module.RoPE2D = pos_embed_module.RoPE2D = rope_cls
    h, w = args.hw
    frame = co.make_frames(1, w, h, args.seed)
    view = co._official_views(torch, frame)[0]
    times = {}
    with torch.inference_mode():
        model = official_model.load_model(args.checkpoint, device="cpu", verbose=False)
        model.eval()
        img, shape = view["img"], view["true_shape"]
        times["encoder"] = best_ms(lambda: model._encode_image(img, shape), args.repeats)
        feat_ls, pos, _ = model._encode_image(img, shape)
        feat = feat_ls[-1]
        state, state_pos = model._init_state(feat, pos)
        mem = model.pose_retriever.mem.expand(1, -1, -1)
        glob = model._get_img_level_feat(feat)
        pose = model.pose_retriever.inquire(glob, mem)
        pose_pos = -torch.ones(1, 1, 2, dtype=pos.dtype)

        def decoders():
            return model._recurrent_rollout(
                state,
                state_pos,
                feat,
                pos,
                pose,
                pose_pos,
                state.clone(),
                img_mask=view["img_mask"],
                reset_mask=view["reset"],
                update=view["update"],
                return_attn=True,
            )

        times["decoders"] = best_ms(decoders, args.repeats)
        _, dec, *_ = decoders()
        times["pose memory read"] = best_ms(lambda: model.pose_retriever.inquire(glob, mem), args.repeats)
        times["pose memory write"] = best_ms(
            lambda: model.pose_retriever.update_mem(mem, glob, dec[-1][:, 0:1]), args.repeats
        )
        d = model.dec_depth
        head_in = [dec[0].float(), dec[d * 2 // 4][:, 1:].float(), dec[d * 3 // 4][:, 1:].float(), dec[d].float()]
        times["all heads"] = best_ms(lambda: model._downstream_head(head_in, shape, pos=pos), args.repeats)
    return {"repo": repo["name"], "torch": torch.__version__, "threads": args.threads, "hw": [h, w], "ms": times}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--official-repo", required=True)
    p.add_argument("--checkpoint", required=True, help="an official-layout .pth (benchmarks/random_checkpoint.py)")
    p.add_argument("--hw", type=lambda s: tuple(int(v) for v in s.split("x")), default=(144, 512))
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    print(json.dumps(profile(args)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
