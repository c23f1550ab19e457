"""``lowlight-mapper train``: unsupervised training of UVLE-Net on a folder of photos."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("train", help="train UVLE-Net (unsupervised, Eqs. 3-6 of the paper) on a folder of photos")
    p.add_argument("--data", required=True, help="folder of photographs (e.g. SICE), read as grey")
    p.add_argument("--out", required=True, help="output weights file (.pt; its ONNX copy for the torch-free CPU "
                   "runtime goes beside it, .onnx); checkpoints go to OUT.ckpt")
    p.add_argument("--steps", type=int, default=2000, help="optimiser steps (default 2000)")
    p.add_argument("--crop", type=int, default=128, help="random crop side in pixels (default 128)")
    p.add_argument("--batch", type=int, default=8, help="crops per step (default 8)")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (paper: 1e-3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the init and the crops")
    p.add_argument("--iterations", type=int, default=5, help="maps applied during training, n (paper: 5)")
    p.add_argument("--update", choices=["bounded", "log"], default="bounded", help="Eq. 2 reading")
    p.add_argument("--exposure", type=float, default=0.6, help="well-exposedness level E (paper: 0.6)")
    p.add_argument("--weights", type=float, nargs=3, default=[0.01, 50.0, 100.0], metavar=("W_IDL", "W_ECL", "W_ISL"),
                   help="Eq. 6 weights (paper: 0.01 50 100); 0 removes a loss")
    p.add_argument("--fast-fraction", type=float, default=0.5,
                   help="share of steps that train the downscaled-map fast path (default 0.5)")
    p.add_argument("--darken", type=float, default=0.0, metavar="P",
                   help="share of crops darkened with the project's low-light camera model (synth.darken: "
                        "linear exposure, Poisson-Gaussian noise, vignetting); 0 = plain crops (paper; default)")
    p.add_argument("--darken-exposure", type=float, nargs=2, default=[0.008, 0.15], metavar=("LO", "HI"),
                   help="linear exposure range of darkened crops, drawn log-uniformly (default 0.008 0.15: "
                        "very_dark is 0.012, dim 0.12)")
    p.add_argument("--content-target", choices=["clean", "input"], default="clean",
                   help="what the information-difference loss compares a darkened crop's output with: the same "
                        "crop darkened without sensor noise (clean, default) or the noisy input (input)")
    p.add_argument("--content-features", choices=["relative", "absolute"], default="relative",
                   help="built-in content features: derivative filters on the image divided by its local mean "
                        "(relative, gain-invariant; default) or on the image itself (absolute, like VGG's: a gain "
                        "and amplified noise change them)")
    p.add_argument("--resume", default=None, help="checkpoint to continue from (OUT.ckpt of an earlier run)")
    p.add_argument("--vgg", default=None, metavar="WEIGHTS.pth",
                   help="torchvision VGG-16 state dict for the information-difference loss "
                        "(default: the built-in structure-filter bank, no weights needed)")
    p.add_argument("--checkpoint-every", type=int, default=200, help="steps between checkpoints")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda", "auto"], help="default cpu")
    p.set_defaults(func=run)


def run(args) -> int:
    import os

    from ..enhance.train import TrainConfig, train
    from ..errors import ConfigError

    threads = os.environ.get("LOWLIGHT_MAPPER_THREADS")
    if threads:
        import torch

        torch.set_num_threads(int(threads))
    cfg = TrainConfig(steps=args.steps, crop=args.crop, batch=args.batch, lr=args.lr, seed=args.seed,
                      iterations=args.iterations, update=args.update, exposure_level=args.exposure,
                      w_idl=args.weights[0], w_ecl=args.weights[1], w_isl=args.weights[2], vgg=args.vgg,
                      fast_fraction=args.fast_fraction, checkpoint_every=args.checkpoint_every, device=args.device,
                      darken=args.darken, darken_exposure=tuple(args.darken_exposure),
                      content_target=args.content_target, content_features=args.content_features)
    try:
        cfg.validate()
    except ValueError as e:
        raise ConfigError(f"train: {e}") from None
    from pathlib import Path

    from .common import check_output

    if args.steps < 1 and not args.resume:
        raise ConfigError("train: --steps must be >= 1 (0 steps would write untrained weights)")
    if Path(args.out).suffix.lower() != ".pt":
        raise ConfigError(f"train: --out {args.out}: the weights file must end in .pt (its ONNX copy is written "
                          "beside it as .onnx)")
    check_output(args.out, "file")
    meta = train(cfg, args.data, args.out, resume=args.resume)
    loss = meta.get("loss_last100", {})
    print(f"wrote {args.out} (and {Path(args.out).with_suffix('.onnx').name}): {meta['steps']} steps in {meta['wall_s']:.0f} s on {meta['images']} images; "
          f"loss (last 100 steps) total {loss.get('total', float('nan')):.3f} "
          f"ecl {loss.get('ecl', float('nan')):.4f} isl {loss.get('isl', float('nan')):.5f} idl {loss.get('idl', float('nan')):.4f}")
    return 0
