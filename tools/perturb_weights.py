"""Matcher weights with every tensor nudged by EPS times its own standard deviation (seeded).

    python tools/perturb_weights.py weights/imp_rootsift.pt nudged.pt --eps 1e-3 --seed 1

A change that means nothing: what `imp eval` and `imp validate` report for the nudged weights
against the originals is the noise floor of a comparison between two weight files on those
sets (the model card's "noise floor of the rule"). Scalars are left as they are.
"""

from __future__ import annotations

import argparse


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("weights")
    parser.add_argument("out")
    parser.add_argument("--eps", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    import torch

    from impcli.models.imp import load_weights, save_model

    model, meta = load_weights(args.weights)
    generator = torch.Generator().manual_seed(args.seed)
    with torch.no_grad():
        for p in model.parameters():
            if p.numel() > 1:
                p.add_(torch.randn(p.shape, generator=generator) * p.std() * args.eps)
    save_model(model, args.out, {**(meta or {}), "perturbed": {"from": args.weights, "eps": args.eps, "seed": args.seed}})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
