"""``bop-oneviewall train refine|score|eval-refine|fixture-weights``.

    bop-oneviewall train refine --meshes DIR --out weights/ [--width 1] [--steps N] [--resume]
    bop-oneviewall train score  --meshes DIR --out weights/ ...
    bop-oneviewall train eval-refine --weights weights/ [--out results/training]
    bop-oneviewall train fixture-weights --fixture ../shared/fixtures/foundationpose_format --out DIR

``--meshes``: any folder of meshes (GSO / ModelNet for real training; the mini-split's
``models/``); without it, procedural primitives are used. ``--width 1`` trains the
FoundationPose layout (GPU recommended); the default 0.125 is the small CPU variant, saved under
``oneviewall-<kind>-w0.125/``. The output folder is a valid ``--weights-dir``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import fields

from ..errors import BopInputError
from ..weights import write_fixture_weights
from .loop import TrainConfig, evaluate_and_plot, train


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "train",
        help="train the learned refiner / scorer on synthetic pairs",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="train_command", required=True)
    d = TrainConfig()
    for kind in ("refine", "score"):
        q = sub.add_parser(kind, help=f"train the {kind} network")
        q.add_argument("--meshes", default=None, help="folder of meshes (default: procedural primitives)")
        q.add_argument("--n-meshes", type=int, default=d.n_meshes, help="procedural meshes when --meshes is not given")
        q.add_argument("--out", default="weights", help="weights folder (checkpoints go to a run folder inside)")
        q.add_argument("--width", type=float, default=d.width, help="width multiplier: 1 = FoundationPose layout")
        q.add_argument("--steps", type=int, default=d.steps)
        q.add_argument("--objects-per-step", type=int, default=d.objects_per_step)
        q.add_argument(
            "--hyp-per-object",
            type=int,
            default=d.hyp_per_object if kind == "refine" else 8,
            help="hypotheses per object (the scorer's group size)",
        )
        q.add_argument("--lr", type=float, default=d.lr, help="Adam learning rate (paper: 1e-4)")
        q.add_argument("--seed", type=int, default=d.seed)
        q.add_argument("--val-every", type=int, default=d.val_every)
        q.add_argument("--n-val", type=int, default=d.n_val, help="held-out validation samples")
        q.add_argument("--rot-deg", type=float, default=d.rot_deg, help="max rotation perturbation, degrees")
        q.add_argument("--trans-frac", type=float, default=d.trans_frac, help="max translation perturbation / D")
        q.add_argument(
            "--crop-size",
            type=int,
            default=d.crop_size,
            help="network crop side (160 = checkpoint layout; smaller only for small widths)",
        )
        q.add_argument("--device", default=d.device)
        q.add_argument("--threads", type=int, default=None, help="torch CPU threads")
        q.add_argument("--resume", action="store_true", help="continue from <run>/model_last.pth")
        q.set_defaults(train_kind=kind)
    e = sub.add_parser("eval-refine", help="pose error before / after refinement on held-out synthetic data")
    e.add_argument("--weights", required=True, help="weights folder or model_best.pth of a refiner")
    e.add_argument("--meshes", default=None)
    e.add_argument("--n-meshes", type=int, default=d.n_meshes)
    e.add_argument("--seed", type=int, default=0, help="the training seed (selects the same held-out meshes)")
    e.add_argument("--samples", type=int, default=16)
    e.add_argument("--iterations", type=int, default=3)
    e.add_argument("--out", default="results/training")
    e.add_argument("--device", default="cpu")
    f = sub.add_parser(
        "fixture-weights",
        help="write the FoundationPose-format fixture's stand-in weights "
        "as a weights folder (random weights: for end-to-end checks only)",
    )
    f.add_argument("--fixture", required=True)
    f.add_argument("--out", required=True)
    return p


def config_from_args(args) -> TrainConfig:
    kw = dict(
        kind=args.train_kind,
        out_dir=args.out,
        meshes=args.meshes,
        n_meshes=args.n_meshes,
        width=args.width,
        steps=args.steps,
        objects_per_step=args.objects_per_step,
        hyp_per_object=args.hyp_per_object,
        lr=args.lr,
        seed=args.seed,
        val_every=args.val_every,
        n_val=args.n_val,
        device=args.device,
        rot_deg=args.rot_deg,
        trans_frac=args.trans_frac,
        num_threads=args.threads,
        crop_size=args.crop_size,
    )
    names = {f.name for f in fields(TrainConfig)}
    return TrainConfig(**{k: v for k, v in kw.items() if k in names})


def main(args) -> int:
    cmd = args.train_command
    if cmd in ("refine", "score"):
        cfg = config_from_args(args)
        res = train(cfg, resume=args.resume)
        print(f"checkpoints in {res['run_dir']} (best validation loss {res['best_val']:.4f}, step {res['step']})")
        return 0
    if cmd == "eval-refine":
        summary = evaluate_and_plot(
            args.weights,
            out_dir=args.out,
            meshes=args.meshes,
            n_meshes=args.n_meshes,
            seed=args.seed,
            n_samples=args.samples,
            iterations=args.iterations,
            device=args.device,
        )
        print(json.dumps(summary, indent=1))
        return 0
    if cmd == "fixture-weights":
        for kind, path in write_fixture_weights(args.fixture, args.out).items():
            print(f"{kind}: {path}")
        return 0
    raise BopInputError(f"unknown train command {cmd!r}")
