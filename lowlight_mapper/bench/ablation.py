"""``lowlight-mapper bench ablation``: UVLE-Net losses and iterations, after Figures 2 and 3 of the paper.

Each variant is trained from the same seed on the same SICE crops for the same (short) number of
steps, then measured on darkened kitchen pairs (KLT tracks confirmed by truth, level ``dark``)
and real low-light photos (corners x coverage, repeatability, brightness, exposure error):

* the full loss (Eq. 6, n = 5), and each of L_idl, L_ecl, L_isl removed (weight 0);
* n = 0, 1, 3, 5, 7 iterations (trained and applied with that n).

The step counts are small (``--quick``: 120 steps of 64 px crops, batch 4; default: 300 steps of
96 px crops, batch 8) so the table shows the direction of each effect, not converged numbers;
the table states them.
"""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path


from .common import Table

log = logging.getLogger(__name__)


def variants() -> list[tuple[str, dict]]:
    return [
        ("full loss, n=5", {}),
        ("without L_idl", {"w_idl": 0.0}),
        ("without L_ecl", {"w_ecl": 0.0}),
        ("without L_isl", {"w_isl": 0.0}),
        ("n=0", {"iterations": 0}),
        ("n=1", {"iterations": 1}),
        ("n=3", {"iterations": 3}),
        ("n=7", {"iterations": 7}),
    ]


def run(args) -> list[Table]:
    from ..data import shared_data_dir
    from ..enhance.api import UVLEEnhancer
    from ..enhance.config import EnhanceConfig
    from ..enhance.train import TrainConfig, train
    from ..enhance.uvle import load_weights
    from .enhance import kitchen_eval, kitchen_frames, load_photos, photos_eval

    quick = bool(getattr(args, "quick", False))
    data = shared_data_dir(getattr(args, "data", None))
    if data is None or not (data / "sice_part1").is_dir():
        t = Table("UVLE-Net ablation", ["note"])
        t.add("shared data (sice_part1) not found: nothing measured")
        return [t]
    steps, crop, batch = (120, 64, 4) if quick else (300, 96, 8)
    n_pairs, n_photos = (6, 12) if quick else (20, 40)
    pairs_geo, dark = kitchen_frames(data, n_pairs)
    photos = load_photos(data, n_photos)
    t = Table(f"UVLE-Net ablation ({steps} training steps of {crop} px crops, batch {batch}, seed 0, SICE part 1; "
              f"{n_pairs} darkened kitchen pairs at 'dark', {len(photos)} photos)",
              ["variant", "final loss", "kitchen conf/pair", "kitchen share", "kitchen brightness", "photo corners x cov",
               "photo repeatability", "photo brightness", "photo exposure err"])
    with tempfile.TemporaryDirectory(prefix="uvle-ablation-") as tmp:
        for name, change in variants():
            t0 = time.time()
            cfg = TrainConfig(steps=steps, crop=crop, batch=batch, seed=0, checkpoint_every=0, **change)
            out = Path(tmp) / "w.pt"
            meta = train(cfg, data / "sice_part1", out)
            net, _ = load_weights(out)
            enh = UVLEEnhancer(EnhanceConfig(method="uvle", iterations=cfg.iterations), net=net)
            k = kitchen_eval(enh, pairs_geo, dark["dark"])
            p = photos_eval(enh, photos)
            t.add(name, meta["loss_last100"].get("total", float("nan")), k["confirmed"], k["share"], k["brightness"],
                  p["corners_x_coverage"], p["repeatability"], p["brightness"], p["exposure_error"])
            log.info("ablation %s: %.0f s", name, time.time() - t0)
    t.notes.append("final loss = mean total loss of the last 100 steps (each variant's own objective, so not "
                   "comparable across loss ablations). Short trainings: effects, not converged figures.")
    return [t]
