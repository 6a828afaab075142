"""Start a run from a checkpoint of the same preset trained before a new optional module existed.

    python scripts/grow_checkpoint.py OLD.pt NEWRUN/last.pt box_geometry_features

Sets the named boolean config fields to true, builds the network, loads every weight of OLD.pt
into it and leaves the new module's own initialisation (e.g. the box head's geometry branch,
whose output layers start at zero, so the network's outputs are unchanged). Refuses a checkpoint
with weights the new network lacks, or a new network that lacks more than the named modules'
weights. The optimizer state is dropped (its parameter list changed); ``train --resume`` then
continues at the checkpoint's step with fresh moments.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import torch

from model.config import config_from_dict, config_to_dict
from model.stereo_rcnn import build_model

# what each optional config field adds to the network (parameter name prefixes)
NEW_MODULES = {"box_geometry_features": ("roi_heads.box_head.geometry",)}


def main(src: str, dst: str, *fields: str) -> int:
    unknown = [f for f in fields if f not in NEW_MODULES]
    if not fields or unknown:
        print(f"grow_checkpoint: fields must be among {', '.join(NEW_MODULES)}; got {', '.join(fields) or 'none'}",
              file=sys.stderr)
        return 2
    if not Path(src).is_file():
        print(f"grow_checkpoint: {src}: no such file", file=sys.stderr)
        return 2
    ckpt = torch.load(src, map_location="cpu", weights_only=False)
    cfg = replace(config_from_dict(ckpt["config"]), **{f: True for f in fields})
    model = build_model(cfg)
    result = model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in ckpt["model"].items()},
                                   strict=False)
    allowed = tuple(p for f in fields for p in NEW_MODULES[f])
    extra = [k for k in result.missing_keys if not k.startswith(allowed)]
    if result.unexpected_keys or extra:
        print(f"grow_checkpoint: {src} does not fit the grown network (unexpected {result.unexpected_keys[:3]}, "
              f"missing {extra[:3]})", file=sys.stderr)
        return 2
    ckpt.update(model=model.state_dict(), config=config_to_dict(cfg), optimizer=None)
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    torch.save(ckpt, dst)
    print(f"wrote {dst}: step {ckpt['step']}, new weights {len(result.missing_keys)}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) < 4:
        print("usage: grow_checkpoint.py OLD.pt NEWRUN/last.pt FIELD [FIELD ...]", file=sys.stderr)
        raise SystemExit(2)
    raise SystemExit(main(*sys.argv[1:]))
